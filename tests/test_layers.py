"""The package's layers read top to bottom: no module imports from a layer above its own.

The order is declared here, once. A module belongs to the first entry that is its name
or a parent package of it. Imports inside functions of the package's own modules are
not allowed either (they hid import loops before): only optional heavy dependencies
(Ray, onnx) may be deferred, and those are not the package's own.
"""

from __future__ import annotations

import ast
from pathlib import Path

import neuroflock

LAYERS: tuple[tuple[str, ...], ...] = (
    ("neuroflock", "neuroflock.commands"),  # the package facade and the CLIs
    ("neuroflock.workflows.reproduce",),  # profiles, stages and the chain that runs them
    ("neuroflock.workflows.report",),  # the HTML report, built from files on disk
    ("neuroflock.workflows",),  # datasets, training, DAgger, evaluation, sweeps, the pool
    ("neuroflock.api", "neuroflock.viz", "neuroflock.envs"),  # envs: the RL environments
    ("neuroflock.simulation",),
    # The registry and the controllers it makes (DNC, Reynolds, CMPC, DMPC) ...
    ("neuroflock.controllers", "neuroflock.controllers.mpc"),
    # ... above the wrappers every controller may go through (the safety filter, the
    # perturbations), the MPC solver and the filter's guarantee check.
    (
        "neuroflock.controllers.safety",
        "neuroflock.controllers.perturb",
        "neuroflock.controllers.latency",
        "neuroflock.controllers.disturbance",
        "neuroflock.controllers.solver",
        "neuroflock.controllers.guarantee",
    ),
    ("neuroflock.learning",),  # neural models, feature encoding, model files
    ("neuroflock.scenarios",),
    ("neuroflock.plants", "neuroflock.costs"),
    ("neuroflock.spatial",),  # the kNN search and the flocking metrics
    ("neuroflock.core",),  # config, io, state, trajectories, errors, locks, geometry, planar
)
ROOT = Path(neuroflock.__file__).parent


def layer_of(module: str) -> int:
    """Index of ``module``'s layer (0 is the top); the longest matching entry wins."""
    best, depth = None, -1
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and name.count(".") > depth:
                best, depth = i, name.count(".")
    if best is None:
        raise AssertionError(f"{module} is in no declared layer")
    return best


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def own_imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """``(imported module, line, inside a function)`` for every import of the package."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = in_function or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    base = ".".join(package.split(".")[: len(package.split(".")) - child.level + 1])
                    base = f"{base}.{child.module}" if child.module else base
                for a in child.names:
                    # ``from pkg import mod`` names a module when pkg/mod exists.
                    full = f"{base}.{a.name}"
                    found.append((full if full in ALL else base, child.lineno, in_function))
            visit(child, inner)

    visit(tree, False)
    return [f for f in found if f[0] == "neuroflock" or f[0].startswith("neuroflock.")]


ALL = modules()


def test_every_module_is_in_a_layer():
    for module in ALL:
        layer_of(module)


def test_no_module_imports_from_a_layer_above():
    bad = []
    for module, path in ALL.items():
        own = layer_of(module)
        for target, line, _ in own_imports(module, path):
            if layer_of(target) < own:
                bad.append(f"{path.relative_to(ROOT.parent)}:{line} {module} -> {target}")
    assert not bad, "imports from a layer above:\n" + "\n".join(bad)


def test_no_function_local_import_of_the_package():
    bad = [
        f"{path.relative_to(ROOT.parent)}:{line} imports {target} inside a function"
        for module, path in ALL.items()
        for target, line, local in own_imports(module, path)
        if local
    ]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_a_violation(tmp_path):
    """The walk itself can fail: an upward import and a local one are both caught."""
    src = tmp_path / "neuroflock" / "core" / "x.py"
    src.parent.mkdir(parents=True)
    src.write_text("from neuroflock.api import simulate\n\ndef f():\n    import neuroflock.io\n")
    got = own_imports("neuroflock.core.x", src)
    assert [(t, local) for t, _, local in got] == [
        ("neuroflock.api", False),
        ("neuroflock.io", True),
    ]
    assert layer_of("neuroflock.api") < layer_of("neuroflock.core.x")


def test_every_declared_layer_names_a_module():
    # A misspelt or removed package would otherwise declare nothing and pass.
    missing = [name for names in LAYERS for name in names if name not in ALL]
    assert not missing, f"declared but not in the package: {missing}"
