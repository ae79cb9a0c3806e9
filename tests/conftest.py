"""Shared test setup: JAX's persistent compilation cache and optional dependencies."""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from types import ModuleType

import jax
import pytest

# Compiles are the slow part of this suite; a persistent cache makes reruns fast.
_CACHE = os.environ.get("NEUROFLOCK_JAX_CACHE") or str(
    Path.home() / ".cache" / "neuroflock" / "jax-tests"
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def require(module: str) -> ModuleType:
    """Import an optional dependency: skip without it, but fail under CI=true."""
    if os.environ.get("CI", "").lower() == "true":
        return importlib.import_module(module)
    return pytest.importorskip(module)
