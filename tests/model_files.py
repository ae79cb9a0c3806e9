"""Test helpers for model folders: an edited copy, a mismatched architecture, and a
run of a standalone NumPy reader with JAX and neuroflock unimportable.

Shared by tests/test_message_model.py, tests/test_message_deploy.py and tests/test_dnc.py;
nothing under ``src/`` imports it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

from neuroflock.learning import message
from neuroflock.learning.message import param_count
from neuroflock.learning.modelio import META_FILE

_BLOCKER = textwrap.dedent(
    """
    import importlib.abc, sys
    class Block(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.split(".")[0] in ("jax", "jaxlib", "flax", "neuroflock", "safetensors"):
                raise ImportError(name)
    sys.meta_path.insert(0, Block())
    """
)


def edited_copy(folder: Path, out: Path, change: Callable[[dict[str, Any]], None]) -> Path:
    """A copy of model ``folder`` in ``out`` with its model.json changed by ``change(doc)``."""
    out.mkdir()
    for p in folder.iterdir():
        (out / p.name).write_bytes(p.read_bytes())
    doc = json.loads((folder / META_FILE).read_text())
    change(doc)
    (out / META_FILE).write_text(json.dumps(doc))
    return out


def hidden9(doc: dict[str, Any]) -> None:
    """Another hidden width of a message model, its count consistent: the weights no
    longer fit."""
    a = doc["architecture"]
    a["hidden"] = 9
    fields = {k: v for k, v in a.items() if k not in ("arch", "parameters")}
    a["parameters"] = param_count(message.MessageSpec(**fields))


def run_without_jax(body: str) -> str:
    """The stdout of ``python -c body`` with jax, flax, neuroflock and safetensors
    unimportable (``body`` dedented; it imports what it needs itself)."""
    code = _BLOCKER + textwrap.dedent(body)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout
