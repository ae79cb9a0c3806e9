"""Checkpoints of a fit: written atomically every epoch, resumed only by a fit of the
same config and data (the fingerprint).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import atomic_path
from neuroflock.learning import models
from neuroflock.learning.modelio import ModelSpec
from neuroflock.workflows.train.config import SESSION_FIELDS, TrainConfig, config_identity

CHECKPOINT_FILE = "checkpoint.safetensors"
CHECKPOINT_FORMAT = "neuroflock-train-checkpoint-v1"


def run_fingerprint(
    cfg: TrainConfig, spec: ModelSpec, shape: tuple, sample: np.ndarray, meta: dict
) -> str:
    # Budgets and patience may change on resume; the cosine schedule depends on epochs.
    fields = config_identity(cfg)
    for k in SESSION_FIELDS:
        fields.pop(k)
    if cfg.lr_schedule != "cosine":
        fields.pop("epochs")
    h = hashlib.sha256()
    h.update(json.dumps([fields, dataclasses.asdict(spec)], sort_keys=True).encode())
    # The data's location is not its identity: a moved dataset still resumes.
    # Nor is its fingerprint a new fact (it hashes the same bytes): models begun before
    # it was recorded still resume.
    meta = {k: v for k, v in meta.items() if k not in ("path", "fingerprint", "fingerprint_error")}
    h.update(json.dumps(jsonable(meta), sort_keys=True, default=str).encode())
    h.update(str(shape).encode())
    h.update(np.ascontiguousarray(sample).tobytes())
    return h.hexdigest()[:16]


def jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    return x


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    from safetensors.numpy import save

    tensors = {}
    for prefix in ("params", "best"):
        for k, v in models.to_tensors(state[prefix]).items():
            tensors[f"{prefix}/{k}"] = v
    for i, leaf in enumerate(jax.tree.leaves(state["opt_state"])):
        tensors[f"opt/{i}"] = np.array(leaf)  # (ascontiguousarray would make 0-d 1-d)
    info = {k: state[k] for k in ("fingerprint", "epoch", "best_epoch", "best_val", "elapsed")}
    info["history"] = state["history"]
    with atomic_path(path) as tmp:
        tmp.write_bytes(
            save(tensors, metadata={"format": CHECKPOINT_FORMAT, "info": json.dumps(info)})
        )


def load_checkpoint(path: Path, spec: ModelSpec, opt_template: Any) -> dict[str, Any]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "np") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118
        if header.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"format {header.get('format')!r}")
        info = json.loads(header["info"])
        out = dict(info)
        for prefix in ("params", "best"):
            flat = {k.split("/", 1)[1]: v for k, v in tensors.items() if k.startswith(prefix + "/")}
            out[prefix] = models.from_tensors(spec, flat)
        leaves, treedef = jax.tree.flatten(opt_template)
        loaded = [tensors[f"opt/{i}"] for i in range(len(leaves))]
        for a, b in zip(leaves, loaded, strict=True):
            if np.shape(a) != np.shape(b):
                raise ValueError("optimiser state does not fit")
        out["opt_state"] = jax.tree.unflatten(treedef, [jnp.asarray(v) for v in loaded])
    except (SafetensorError, OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"cannot resume from {str(path)!r}: {exc}") from None
    return out
