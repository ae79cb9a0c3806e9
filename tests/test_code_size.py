"""Every module of the package holds one thing (issues #31 and #46).

Over the whole of ``src/neuroflock`` (its sub-packages included): every module is under
600 lines, no function (nested ones included) is over 100 lines, and no function takes
more than 8 parameters (``self`` and ``cls`` not counted). A module or a function past
these sizes was each time one that did several things (the 1,591-line report.py,
reproduce's 234-line ``_reproduce``, train's 244-line ``fit``, the 1,046-line
safety.py holding two filters, DAgger's 14-parameter entry); many parameters travel
together as a small frozen dataclass instead (the recipe's ``DaggerRecipe``, the
runner's ``LoopOptions``). A config dataclass's generated constructor is not a
function of the source, so its fields are not counted.
"""

from __future__ import annotations

import ast
from pathlib import Path

import neuroflock

PACKAGE = Path(neuroflock.__file__).parent
MODULE_LINES = 600
"""A module has fewer lines than this."""
FUNCTION_LINES = 100
"""A function (decorators, docstring and body) has at most this many lines."""
MAX_PARAMETERS = 8
"""A function takes at most this many parameters (``self``/``cls`` not counted)."""


def _parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> list[str]:
    a = fn.args
    names = [p.arg for p in (*a.posonlyargs, *a.args, *a.kwonlyargs)]
    names += [f"*{p.arg}" for p in (a.vararg, a.kwarg) if p is not None]
    return [n for n in names if n not in ("self", "cls")]


def functions(path: Path) -> list[tuple[str, int, int, int]]:
    """``(qualified name, first line, lines, parameters)`` of every function and method
    in ``path``, nested ones included; a function's lines run from its first decorator
    to its end."""
    found: list[tuple[str, int, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                    lines = child.end_lineno - first + 1
                    found.append((name, first, lines, len(_parameters(child))))
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), str(path)), "")
    return found


def function_lengths(path: Path) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, lines)`` of every function in ``path``."""
    return [(name, line, n) for name, line, n, _ in functions(path)]


def package_modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _where(p: Path) -> str:
    return p.relative_to(PACKAGE.parent).as_posix()


def test_the_walk_finds_every_layer():
    # Sub-packages and top-level modules are found too (an empty walk would pass).
    names = {p.relative_to(PACKAGE).as_posix() for p in package_modules()}
    assert {
        "simulation.py",
        "core/fields.py",
        "spatial/neighbors.py",
        "controllers/safety/__init__.py",
        "controllers/mpc/cmpc.py",
        "workflows/dataset/reader.py",
        "workflows/report/page.py",
        "commands/cli.py",
    } <= names


def test_no_module_reaches_600_lines():
    big = [
        f"{_where(p)}: {n} lines"
        for p in package_modules()
        if (n := len(p.read_text().splitlines())) >= MODULE_LINES
    ]
    assert not big, f"modules of {MODULE_LINES} lines or more:\n" + "\n".join(big)


def test_no_function_is_over_100_lines():
    long = [
        f"{_where(p)}:{line} {name}: {n} lines"
        for p in package_modules()
        for name, line, n, _ in functions(p)
        if n > FUNCTION_LINES
    ]
    assert not long, f"functions over {FUNCTION_LINES} lines:\n" + "\n".join(long)


def test_no_function_takes_more_than_8_parameters():
    many = [
        f"{_where(p)}:{line} {name}: {k} parameters"
        for p in package_modules()
        for name, line, _, k in functions(p)
        if k > MAX_PARAMETERS
    ]
    assert not many, f"functions of more than {MAX_PARAMETERS} parameters:\n" + "\n".join(many)


def test_the_counter_sees_nested_functions_and_decorators(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "import functools\n\n"
        "@functools.cache\n"
        "def outer():\n"
        "    def inner():\n"
        "        return 1\n"
        "    return inner\n\n"
        "class C:\n"
        "    def method(self):\n"
        "        pass\n"
    )
    assert function_lengths(src) == [("outer", 3, 5), ("outer.inner", 5, 2), ("C.method", 10, 2)]


def test_the_counter_counts_every_kind_of_parameter_but_self(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        "def f(a, /, b, *args, c, d=1, **kw):\n"
        "    pass\n\n"
        "class C:\n"
        "    def m(self, x):\n"
        "        pass\n\n"
        "    @classmethod\n"
        "    def k(cls):\n"
        "        pass\n"
    )
    assert [(n, k) for n, _, _, k in functions(src)] == [("f", 6), ("C.m", 1), ("C.k", 0)]
