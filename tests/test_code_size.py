"""``workflows/`` stays in modules that each hold one thing (issue #31).

Every module of the package's workflows layer (its sub-packages included) is under
600 lines, and no function in it, nested ones included, is over 120 lines: a module or
a function past these sizes was each time one that did several things (the 1,591-line
report.py, reproduce's 234-line ``_reproduce``, train's 244-line ``fit``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import neuroflock

WORKFLOWS = Path(neuroflock.__file__).parent / "workflows"
MODULE_LINES = 600
"""A workflows module has fewer lines than this."""
FUNCTION_LINES = 120
"""A function of workflows (decorators, docstring and body) has at most this many lines."""


def function_lengths(path: Path) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, lines)`` of every function and method in ``path``,
    nested ones included; a function's lines run from its first decorator to its end."""
    found: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                    found.append((name, first, child.end_lineno - first + 1))
                visit(child, f"{name}.")
            else:
                visit(child, prefix)

    visit(ast.parse(path.read_text(), str(path)), "")
    return found


def workflows_modules() -> list[Path]:
    return sorted(WORKFLOWS.rglob("*.py"))


def test_workflows_has_modules_to_check():
    # The sub-packages' modules are found too (an empty walk would pass every check).
    names = {p.relative_to(WORKFLOWS).as_posix() for p in workflows_modules()}
    assert {"pool.py", "dataset/reader.py", "report/page.py", "reproduce/stages.py"} <= names


def test_no_workflows_module_reaches_600_lines():
    big = [
        f"{p.relative_to(WORKFLOWS.parent)}: {n} lines"
        for p in workflows_modules()
        if (n := len(p.read_text().splitlines())) >= MODULE_LINES
    ]
    assert not big, f"modules of {MODULE_LINES} lines or more:\n" + "\n".join(big)


def test_no_workflows_function_is_over_120_lines():
    long = [
        f"{p.relative_to(WORKFLOWS.parent)}:{line} {name}: {n} lines"
        for p in workflows_modules()
        for name, line, n in function_lengths(p)
        if n > FUNCTION_LINES
    ]
    assert not long, f"functions over {FUNCTION_LINES} lines:\n" + "\n".join(long)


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
