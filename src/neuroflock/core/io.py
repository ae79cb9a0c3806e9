"""Files: atomic writes and the trajectory store.

Every file is written under a temporary name in its target folder and renamed
into place, so a killed job never leaves a half-written file under the real name.
Trajectory files are ``.npz`` archives read with ``allow_pickle=False`` (loading
never executes code from the file) that carry their format tag, package version
and the run's config as JSON.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.trajectory import Trajectory
from neuroflock.core.version import __version__

TRAJECTORY_FORMAT = "neuroflock-trajectory-v1"
_ARRAYS = ("pos", "vel", "acc", "pred_pos", "pred_vel", "obstacles", "target")


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600 files; give the result the usual permissions under the umask.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, data: Any) -> None:
    """Write ``data`` as indented JSON, atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def save_trajectory(path: str | Path, traj: Trajectory, config: dict[str, Any]) -> None:
    """Store ``traj`` with its run ``config`` (a plain dict) in an ``.npz`` file."""
    meta = {
        "format": TRAJECTORY_FORMAT,
        "version": __version__,
        "dt": traj.dt,
        "eta": traj.eta,
        "config": config,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(
            fh,
            meta=np.array(json.dumps(meta)),
            **{k: getattr(traj, k) for k in _ARRAYS},
        )


def load_trajectory(path: str | Path) -> tuple[Trajectory, dict[str, Any]]:
    """Read a trajectory file written by :func:`save_trajectory`.

    Returns the trajectory and the run's config dict. Raises FileFormatError for a
    missing, corrupt or foreign file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"trajectory file {str(path)!r} not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: np.asarray(data[k]) for k in _ARRAYS}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError, EOFError):
        raise FileFormatError(
            f"{str(path)!r} is not a readable neuroflock trajectory file (corrupt or foreign)"
        ) from None
    if not isinstance(meta, dict) or meta.get("format") != TRAJECTORY_FORMAT:
        raise FileFormatError(
            f"{str(path)!r} has format {meta.get('format') if isinstance(meta, dict) else None!r},"
            f" expected {TRAJECTORY_FORMAT!r}"
        )
    _b, s1 = arrays["pos"].shape[:2]
    if arrays["vel"].shape != arrays["pos"].shape or (s1 - 1) != arrays["acc"].shape[1] * int(
        meta["eta"]
    ):
        raise FileFormatError(f"{str(path)!r} has inconsistent array shapes")
    traj = Trajectory(**arrays, dt=float(meta["dt"]), eta=int(meta["eta"]))
    return traj, meta["config"]
