"""Issue #47's three hostile inputs: a cluster address that does not answer (or is not
Ray), the safety filter on a plant outside its proof, and flags that cannot act
together (commands/modes.py: one rule, walked pairwise here)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from conftest import require
from neuroflock.commands.cli import main, make_parser, subparser
from neuroflock.commands.modes import DEFAULT, MODES, RUN_FLAGS, check_flags
from neuroflock.controllers.guarantee import filter_guarantee
from neuroflock.core.config import PerturbConfig, PlantConfig, RunConfig, SafetyConfig
from neuroflock.core.errors import ConfigError
from neuroflock.workflows.evaluate import markdown_table
from neuroflock.workflows.report.cells import row_name

CONNECT_LIMIT = 30.0
"""Issue #47: an address that does not answer costs at most this many seconds."""

# ------------------------------------------------------------------ Ray addresses


@pytest.fixture
def mute_listener() -> Iterator[str]:
    """``127.0.0.1:PORT`` of a TCP listener that takes connections and never answers."""
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(8)
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except OSError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield f"127.0.0.1:{server.getsockname()[1]}"
    finally:
        stop.set()
        thread.join(2)
        for conn in held:
            conn.close()
        server.close()


def _refused_address() -> str:
    """An address on this host where nothing listens (bound, then closed)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return f"127.0.0.1:{port}"


def test_generate_at_an_address_nothing_answers_fails_in_seconds(tmp_path):
    # The issue's command, as a user runs it: it hung for 7 min before.
    cmd = [sys.executable, "-m", "neuroflock.commands.cli", "generate", "basic", "--runs", "2"]
    cmd += ["--agents", "8", "--time", "3", "--ray", "127.0.0.1:1", "--out", str(tmp_path / "g")]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - t0
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert wall < CONNECT_LIMIT
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr  # no Ray log lines, no progress bar
    assert lines[0].startswith("neuroflock: error: cannot reach Ray at '127.0.0.1:1'")
    assert "ray status" in lines[0] and "port" in lines[0]
    assert not (tmp_path / "g").exists() or not any((tmp_path / "g").iterdir())


def _cli_error(argv: list[str], capfd: pytest.CaptureFixture[str]) -> tuple[str, float]:
    t0 = time.monotonic()
    code = main(argv)
    wall = time.monotonic() - t0
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2, err
    assert len(err) == 1, err
    return err[0], wall


@pytest.mark.parametrize("command", ["generate", "reproduce"])
def test_an_address_that_answers_but_is_not_ray_is_one_line(
    command, mute_listener, tmp_path, capfd
):
    require("ray")
    argv = ["reproduce", "--only", "basic"] if command == "reproduce" else ["generate", "basic"]
    argv += ["--ray", mute_listener, "--out", str(tmp_path / "o")]
    line, wall = _cli_error(argv, capfd)
    assert wall < CONNECT_LIMIT
    assert f"cannot reach Ray at '{mute_listener}'" in line
    assert "not as a Ray head node" in line and "ray status" in line


def test_reproduce_at_an_address_nothing_answers_is_one_line(tmp_path, capfd):
    require("ray")
    address = _refused_address()
    line, wall = _cli_error(["reproduce", "--ray", address, "--out", str(tmp_path / "r")], capfd)
    assert wall < CONNECT_LIMIT
    assert line.startswith(f"neuroflock: error: cannot reach Ray at '{address}'")
    assert "refused" in line.lower()


# ------------------------------------------------------- the filter's assumptions


def test_filter_guarantee_names_each_broken_assumption():
    cbf = SafetyConfig(filter="cbf")
    assert filter_guarantee(RunConfig()) is None  # no filter, nothing to say
    assert filter_guarantee(RunConfig(safety=cbf)) == ("proved", "")
    quad = RunConfig(safety=cbf, plant=PlantConfig(kind="quadrotor"))
    kind, why = filter_guarantee(quad)
    assert kind == "none" and "quadrotor" in why and "assumption 4" in why
    windy = RunConfig(safety=cbf, perturb=PerturbConfig(wind=0.1))
    kind, why = filter_guarantee(windy)
    assert kind == "none" and "perturb.wind" in why and "assumption 5" in why
    # Sensing noise does not touch the filter, which reads an exact range sensor.
    noisy = RunConfig(safety=cbf, perturb=PerturbConfig(pos_noise=0.2, delay=2))
    assert filter_guarantee(noisy) == ("proved", "")


def test_filter_on_the_quadrotor_warns_once_and_records_it(tmp_path, capfd):
    out = tmp_path / "q"
    argv = ["simulate", "basic3d", "--plant", "quadrotor", "--safety", "cbf", "--agents", "4"]
    argv += ["--runs", "1", "--time", "0.6", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    err = capfd.readouterr().err
    warned = [ln for ln in err.splitlines() if ln.startswith("neuroflock: warning:")]
    assert len(warned) == 1, err
    assert "guarantee does not hold" in warned[0] and "quadrotor" in warned[0]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["guarantee"] == "none" and "assumption 4" in metrics["guarantee_why"]


def test_rows_without_guarantee_are_marked_in_tables():
    rows = {
        "reynolds@cbf": {"guarantee": "none", "guarantee_why": "the quadrotor plant"},
        "cmpc@cbf": {"guarantee": "proved", "guarantee_why": ""},
        "cmpc": {},
    }
    text = markdown_table(rows, "flocking")
    lines = text.splitlines()
    assert lines[2].startswith("| reynolds@cbf \u2020 |")
    assert lines[3].startswith("| cmpc@cbf |") and lines[4].startswith("| cmpc |")
    assert "\u2020 no guarantee from the safety filter: the quadrotor plant" in text
    assert "&dagger;" in row_name("r", rows["reynolds@cbf"])
    assert "dagger" not in row_name("c", rows["cmpc@cbf"]) + row_name("c", None)


# ------------------------------------------------------ flags that cannot act together


def test_the_issue_sweep_and_sizes_exit_2_naming_both(tmp_path, capfd):
    argv = ["evaluate", "basic", "--controllers", "reynolds", "--sweep", "noise=0,1"]
    argv += ["--sizes", "30,35", "--out", str(tmp_path / "e")]
    line, _ = _cli_error(argv, capfd)
    assert "--sweep" in line and "--sizes" in line
    assert not (tmp_path / "e").exists()  # refused before any work


PARSER = make_parser()
COMMANDS = tuple(next(a for a in PARSER._actions if hasattr(a, "choices") and a.choices).choices)
ONE_MODE = {
    "simulate": "one closed loop: every run flag shapes it",
    "animate": "draws one run",
    "dataset": "its own sub-subcommand (info)",
    "train": "its flags are checked by train itself (--dagger-* without --dagger, "
    "--resume with --fresh)",
    "export": "one export",
    "models": "one listing",
}
"""Subcommands without modes, each with why: a new subcommand must be classified here or
in commands.modes.MODES."""


def _options(command: str) -> set[str]:
    sub = subparser(PARSER, command)
    return {o for a in sub._actions for o in a.option_strings if o not in ("-h", "--help")}


def _argv(command: str, *flags: str) -> list[str]:
    """A command line giving ``flags`` with a plausible value each (only the rule reads it)."""
    sub = subparser(PARSER, command)
    out: list[str] = []
    for flag in flags:
        name, _, value = flag.partition("=")
        action = sub._option_string_actions[name]
        out += [name] if action.nargs == 0 else [name, value or "x"]
    return out


def test_every_subcommand_and_flag_is_classified():
    assert set(COMMANDS) == set(MODES) | set(ONE_MODE), "classify the new subcommand"
    for command, modes in MODES.items():
        assert modes.classified() == _options(command), command
        overlap = set(modes.only) & set(modes.everywhere)
        assert not overlap, f"{command}: {overlap} both everywhere and in some modes"
    assert _options("simulate") >= RUN_FLAGS


def _mode_values(command: str) -> list[tuple[str, str]]:
    """``(mode, mode flag as given)``: every declared mode with a flag that selects it."""
    out = [(DEFAULT, "")]
    for mode in MODES[command].modes:
        flag, _, value = mode.partition("=")
        out.append((mode, f"{flag}={value or 'somewhere:6379'}"))
    return out


@pytest.mark.parametrize("command", sorted(MODES))
def test_flags_walked_pairwise_against_every_mode(command):
    modes = MODES[command]
    sub = subparser(PARSER, command)
    flags = sorted(_options(command) - {m.split("=")[0] for m in modes.modes})
    checked = 0
    for mode, chooser in _mode_values(command):
        for flag in flags:
            argv = _argv(command, *([chooser] if chooser else []), flag)
            acts = modes.only.get(flag)
            if acts is None or mode in acts:
                check_flags(command, sub, argv)  # acts: no complaint
                continue
            with pytest.raises(ConfigError) as err:
                check_flags(command, sub, argv)
            shown = chooser.split("=")[0] if chooser else acts[0].split("=")[0]
            assert flag in str(err.value) and shown in str(err.value), str(err.value)
            checked += 1
    assert checked >= 1  # each subcommand with modes has a flag that does not act somewhere


@pytest.mark.parametrize("command", sorted(MODES))
def test_two_mode_flags_exit_naming_both(command):
    flags = list(dict.fromkeys(m.split("=")[0] for m in MODES[command].modes))
    sub = subparser(PARSER, command)
    for i, a in enumerate(flags):
        for b in flags[i + 1 :]:
            with pytest.raises(ConfigError, match=f"{a} and {b} cannot be given together"):
                check_flags(command, sub, _argv(command, a, b))


def test_given_flags_resolve_abbreviations_and_equals():
    sub = subparser(PARSER, "evaluate")
    with pytest.raises(ConfigError, match="--mpc-max-agents acts only with --sizes"):
        check_flags("evaluate", sub, ["basic", "--mpc-max=5", "--out", "o"])
    with pytest.raises(ConfigError, match="--plant has no effect with --compare-plants"):
        check_flags("evaluate", sub, ["basic3d", "--compare-plants", "--plant", "quadrotor"])
    # A value that looks like a flag's name is a value.
    check_flags("evaluate", sub, ["basic", "--out", "--sizes", "--controllers", "cmpc"])


def test_generate_workers_act_with_a_local_cluster_only():
    sub = subparser(PARSER, "generate")
    check_flags("generate", sub, ["basic", "--workers", "2", "--ray", "local"])
    check_flags("generate", sub, ["basic", "--workers", "2"])
    with pytest.raises(ConfigError, match="--workers has no effect with --ray"):
        check_flags("generate", sub, ["basic", "--workers", "2", "--ray=h:6379"])


def test_reproduce_plan_refuses_what_it_would_ignore(tmp_path, capfd):
    line, _ = _cli_error(["reproduce", "--plan", "--workers", "4"], capfd)
    assert "--workers has no effect with --plan" in line
    assert Path.cwd().joinpath(".reproduce.lock").exists() is False
