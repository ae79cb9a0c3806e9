"""Shared test setup: JAX's persistent compilation cache, optional dependencies and
the jitted value-and-gradient pair of the MPC tests."""

from __future__ import annotations

import gc
import importlib
import os
from functools import partial
from pathlib import Path
from types import ModuleType

import jax
import pytest

from neuroflock.controllers.solver import autodiff

# Compiles are the slow part of this suite; a persistent cache makes reruns fast.
_CACHE = os.environ.get("NEUROFLOCK_JAX_CACHE") or str(
    Path.home() / ".cache" / "neuroflock" / "jax-tests"
)
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop every compiled program after each test module. Each XLA CPU executable
    holds memory maps of its own; the whole suite in one process reached Linux's
    default limit of 65,530 maps (vm.max_map_count) near its end and died with a
    segmentation fault. Modules share their jitted functions within the module."""
    yield
    jax.clear_caches()
    gc.collect()


def require(module: str) -> ModuleType:
    """Import an optional dependency: skip without it, but fail under CI=true."""
    if os.environ.get("CI", "").lower() == "true":
        return importlib.import_module(module)
    return pytest.importorskip(module)


# One jitted pair for every MPC test module: the compiled programs are shared.
@partial(jax.jit, static_argnums=0)
def vg(ctrl, x, state):
    """The controller's hand-derived value and gradient (its own pair layout)."""
    return ctrl.value_and_grad(x, ctrl.context(state))


@partial(jax.jit, static_argnums=0)
def ref_vg(ctrl, x, state):
    """The reference objective (dense over all pairs) and its jax.grad."""
    return autodiff(lambda y: ctrl.reference_cost(y, state))(x)
