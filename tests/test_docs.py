"""The documentation: no dates or lab-notebook words, a short README, complete generated
references, guide commands that parse and name things that exist, results pages
generated from result folders, and a site whose nav points at real pages."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import re
import shlex
import sys
from pathlib import Path
from types import ModuleType

import pytest

from neuroflock.commands.cli import make_parser
from neuroflock.controllers.base import controller_names
from neuroflock.core.version import STAMP_FILE
from neuroflock.learning.modelio import shipped_models
from neuroflock.scenarios import scenario_names
from neuroflock.workflows.evaluate import parse_controllers
from neuroflock.workflows.report.markdown import write_results_pages

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MONTHS = (
    "January|February|March|April|May|June|July|August|September|October|November|December|"
    "Jan|Feb|Mar|Apr|Jun|Jul|Aug|Sep|Sept|Oct|Nov|Dec"
)
DATED = re.compile(
    rf"\b\d{{4}}-\d{{2}}-\d{{2}}\b"  # 2026-12-24
    rf"|\b(?:{MONTHS})\.? \d{{1,2}}(?:st|nd|rd|th)?\b"  # Dec 24, December 24th
    rf"|\b\d{{1,2}} (?:{MONTHS}) \d{{4}}\b"  # 24 December 2026
    r"|(?i:\bsessions?\b)"
)
"""A date (ISO or with a month's name) or the word "session": history belongs in
CHANGELOG.md."""


def _script(name: str) -> ModuleType:
    """``scripts/NAME.py`` as a module (the scripts are not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def _pages() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _docstrings(path: Path) -> list[tuple[int, str]]:
    """``(line, text)`` of every docstring of a module: its own, its classes' and
    functions', and the attribute docstrings under its constants and fields (every
    string that stands as a statement)."""
    tree = ast.parse(path.read_text(), str(path))
    return [
        (node.lineno, node.value.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr)
        and isinstance(node.value, ast.Constant)
        and isinstance(node.value.value, str)
    ]


def test_the_pattern_finds_what_it_must():
    for text in ("on 2026-12-24", "Dec 24", "December 24th", "24 December 2026", "a Session"):
        assert DATED.search(text), text
    for text in ("basic-dnn", "seed 2024", "100 runs", "a May be", "sessionless"):
        assert not DATED.search(text), text


def test_no_dates_or_session_in_readme_docs_and_docstrings():
    found = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()[:80]}"
        for p in _pages()
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if DATED.search(line)
    ]
    for path in sorted((ROOT / "src").rglob("*.py")):
        for line, doc in _docstrings(path):
            for j, text in enumerate(doc.splitlines()):
                if DATED.search(text):
                    found.append(f"{path.relative_to(ROOT)}:{line + j}: {text.strip()[:80]}")
    assert not found, "dates or 'session' outside CHANGELOG.md:\n" + "\n".join(found)


def test_readme_is_a_guide_of_at_most_200_lines():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    for command in ("bash scripts/demo.sh", "bash scripts/test.sh"):
        assert command in text


def test_the_readme_models_table_is_the_generated_one():
    table = _script("shipped_table")
    text = (ROOT / "README.md").read_text()
    assert table.readme_with_table(text) == text, "run python scripts/shipped_table.py --readme"


# --- generated references ------------------------------------------------------------------


@pytest.fixture(scope="module")
def reference() -> ModuleType:
    return _script("docs_reference")


def test_every_flag_and_config_field_has_help(reference):
    assert reference.cli_missing_help() == []
    assert reference.config_missing_help() == []


def test_the_cli_reference_names_every_subcommand_and_flag(reference):
    page = reference.cli_markdown()
    commands = list(reference.commands())
    assert len(commands) > 8  # the program and its subcommands, nested ones too
    for path, _, parser in commands:
        assert f"`{' '.join(path)}`" in page
        for action in parser._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert f"`{flag}`" in page, (path, flag)


def test_the_config_reference_has_every_field_with_its_default(reference):
    page = reference.config_markdown()
    sections = reference.config_fields()
    assert "[scenario]" in sections and "[plant.quad]" in sections and "TrainConfig" in sections
    rows = {r.path: r for rs in sections.values() for r in rs}
    for path in ("scenario.agents", "safety.gamma", "perturb.dropout", "dmpc.omega", "lr"):
        assert f"| `{path}` |" in page
    # Defaults come from an instance: DMPC's differ from CMPC's.
    assert rows["cmpc.omega"].default == 2000.0 and rows["dmpc.omega"].default == 150.0
    # Ranges are read from the checks, units from the text.
    assert rows["perturb.dropout"].range == "in [0, 1)"
    assert rows["safety.gamma"].range == "in (0, 1]"
    assert rows["scenario.agents"].range == "at least 2"
    assert rows["plant.quad.ixx"].unit == "kg m^2"


def test_units_and_ranges_are_read_from_the_text(reference):
    assert reference.unit_of("Roll inertia Ixx (kg m^2).") == "kg m^2"
    assert reference.unit_of("SD of positions [length], >= 0.") == "length"
    assert reference.unit_of("Total mass m (kg, Table IV).") == "kg"
    assert reference.unit_of("The paper's value (Table IV).") == ""
    assert reference.range_of("Probability, in [0, 1); >= 0") == "in [0, 1); >= 0"


# --- the guide's commands ------------------------------------------------------------------


def _guide_commands() -> list[tuple[str, list[str]]]:
    """``(where, argv)`` of every ``neuroflock`` line in a bash block of the guide
    and the README (continuation lines joined, comments and environment dropped)."""
    out = []
    for page in [ROOT / "README.md", *sorted((DOCS / "guide").glob("*.md"))]:
        blocks = re.findall(r"```bash\n(.*?)```", page.read_text(), flags=re.S)
        for block in blocks:
            for line in block.replace("\\\n", " ").splitlines():
                words = shlex.split(line, comments=True)
                while words and re.match(r"^[A-Z_]+=", words[0]):
                    words.pop(0)
                if words and words[0] == "neuroflock":
                    out.append((f"{page.name}: {line.strip()[:60]}", words[1:]))
    return out


def _check_names(args: argparse.Namespace, made: set[str]) -> None:
    """Scenario, controller and model names of a parsed command exist (a model is
    shipped, or a folder an earlier command of the guide writes)."""
    if isinstance(getattr(args, "scenario", None), str):
        assert args.scenario in scenario_names(), args.scenario
    if getattr(args, "controller", None):
        assert args.controller in controller_names(), args.controller
    models = [args.model] if getattr(args, "model", None) else []
    if isinstance(getattr(args, "controllers", None), str):
        for spec in parse_controllers(args.controllers):
            assert spec.name in controller_names(), spec.name
            models += [spec.model] if spec.model else []
    shipped = set(shipped_models())
    for model in models:
        for member in model.split("+"):
            assert member in shipped or member in made, f"unknown model {member}"


def test_every_guide_command_parses_and_names_what_exists():
    commands = _guide_commands()
    assert len(commands) >= 20
    parser = make_parser()
    made: set[str] = set()
    for where, argv in commands:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:
            raise AssertionError(f"{where}: does not parse") from exc
        _check_names(args, made)
        made.update(str(v) for v in vars(args).values() if isinstance(v, str | Path))
        assert where  # every command was checked


# --- results pages -------------------------------------------------------------------------


def _row(d: float, sd: float, vc: float, runs: int = 20, **extra: float) -> dict:
    return {
        "runs": runs,
        "final_diameter_mean": d,
        "final_diameter_sd": sd,
        "final_vc_mean": vc,
        "final_vc_sd": 0.002,
        "ic_count": 0,
        "ic_rate": 0.0,
        "components_final_mean": 1.0,
        **extra,
    }


@pytest.fixture
def folders(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A reproduce folder of one evaluation, a sweep folder and a safety folder, in the
    formats their writers use (evaluation.json, robustness_KIND.json, *.jsonl)."""
    rep = tmp_path / "rep"
    basic = rep / "eval" / "basic"
    basic.mkdir(parents=True)
    rows = {"cmpc": _row(22.0, 1.0, 0.03), "dnc-basic-dnn": _row(23.5, 1.2, 0.04)}
    (basic / "evaluation.json").write_text(json.dumps({"rows": rows, "stats": {}}))
    stamp = {"profile": "quick", "git_commit": "abc123def4567890", "machine": "Test CPU, 2 cores"}
    (rep / STAMP_FILE).write_text(json.dumps(stamp))
    sweep = tmp_path / "robust"
    sweep.mkdir()
    doc = {
        "kind": "noise",
        "config": {"scenario": {"name": "basic", "agents": 30}},
        "stamp": {"git_commit": "fedcba9876543210", "machine": "Sweep CPU"},
        "rows": [
            {"level": 0.0, "controller": "cmpc", **_row(22.0, 1.0, 0.03)},
            {"level": 0.2, "controller": "cmpc", **_row(25.5, 1.0, 0.05)},
        ],
    }
    (sweep / "robustness_noise.json").write_text(json.dumps(doc))
    safety = tmp_path / "safety"
    safety.mkdir()
    base = {"scenario": "basic", "obstacles": 5, "controller": "dnc", "model": "basic-dnn"}
    lines = [
        {**base, "filter": f, "agents": 30, "runs": 10, "final_diameter_mean": d, "ic_count": ic}
        for f, d, ic in (("none", 20.0, 3), ("cbf", 21.0, 0))
    ]
    (safety / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return rep, sweep, safety


def test_results_pages_are_generated_from_the_folders(tmp_path, folders):
    rep, sweep, safety = folders
    out = tmp_path / "pages"
    written = write_results_pages(out, rep, [sweep], [safety])
    assert [p.name for p in written] == ["index.md", "robustness.md", "safety.md"]
    index = (out / "index.md").read_text()
    assert "*From profile `quick`, commit `abc123def456`, machine: Test CPU, 2 cores" in index
    # The report's judgement: the DNN's 23.5 is within 10% of CMPC's 22.0 (Table I).
    assert re.search(r"- \*\*PASS\*\*.*dnc-basic-dnn final diameter within 10% of CMPC", index)
    assert "| `dnc-basic-dnn` | 20 | 23.50 ± 1.20 |" in index
    assert "| 22.81 |" in index  # the paper's DNC-DNN diameter beside ours
    robust = (out / "robustness.md").read_text()
    assert "commit `fedcba987654`, machine: Sweep CPU" in robust
    assert "| 0.2 | `cmpc` | 20 | 25.500 |" in robust
    page = (out / "safety.md").read_text()
    assert "| 30 | 10 | basic | `basic-dnn` | cbf | 0 |" in page
    assert "+5.0%" in page and "commit `not recorded`" in page


def test_the_pages_say_what_the_figures_mean_once(tmp_path, folders):
    rep, sweep, _ = folders
    write_results_pages(tmp_path, rep, [sweep, sweep])
    robust = (tmp_path / "robustness.md").read_text()
    assert robust.count("**dropout**: the") == 1  # the prose once, the tables twice
    assert robust.count("### noise") == 2


# --- the site ------------------------------------------------------------------------------


def test_the_nav_names_pages_that_exist_or_are_optional():
    hooks = (ROOT / "scripts" / "mkdocs_hooks.py").read_text()
    declared = re.search(r"^OPTIONAL_PAGES = \((.*?)\)", hooks, flags=re.M | re.S)
    assert declared is not None
    optional = set(re.findall(r'"([a-z_]+\.md)"', declared.group(1)))
    generated = {"reference/cli.md", "reference/config.md", "changelog.md"}
    nav = re.findall(r":\s+([\w/]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), flags=re.M)
    assert len(nav) > 20
    for page in nav:
        assert (DOCS / page).exists() or page in optional | generated, page
