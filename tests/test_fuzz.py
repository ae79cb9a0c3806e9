"""Property-based fuzzing of everything a user hands the CLI (issue #17).

Whatever the input (a ``--set KEY=VALUE`` of any value and type, random or damaged
model files, trajectory files or dataset chunks), only two outcomes are allowed: a
valid run (status 0) or status 2 with exactly one ``neuroflock: error:`` line on
stderr, the last one, and no traceback anywhere. At the API level, the loaders may
raise only their one-line :class:`~neuroflock.core.errors.FileFormatError` (and
:class:`~neuroflock.core.errors.ConfigError`).

Budgets are fixed and the examples derandomized, so the suite is reproducible and
fast enough for CI; ``NEUROFLOCK_FUZZ_SCALE=10`` multiplies every budget for a longer
local hunt (the examples then differ from CI's).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import shutil
import struct
import tempfile
import typing
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, currently_in_test_context, event, example, given, settings
from hypothesis import strategies as st

from neuroflock.commands.cli import main
from neuroflock.core.config import PENALTY_FORMS, RULES, RunConfig
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.io import load_trajectory
from neuroflock.learning.modelio import META_FILE, WEIGHTS_FILE, load_model, save_model
from neuroflock.workflows.dataset.layout import ABSENT, ARRAYS, ENTRY
from neuroflock.workflows.dataset.reader import open_dataset
from test_dnc import make_model

SCALE = max(1, int(os.environ.get("NEUROFLOCK_FUZZ_SCALE", "1")))


def budget(examples: int) -> settings:
    """Fixed, derandomized settings of ``examples`` examples (times SCALE)."""
    return settings(
        max_examples=examples * SCALE,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[
            HealthCheck.too_slow,
            HealthCheck.filter_too_much,
            HealthCheck.data_too_large,
            HealthCheck.large_base_example,
        ],
    )


# --- the CLI outcome -------------------------------------------------------------------

ERROR = "neuroflock: error:"


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` with its own stdout and stderr (capsys does not reset between
    hypothesis examples). An exception escaping ``main`` fails the test as it is."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(argv)
    return status, out.getvalue(), err.getvalue()


def check_outcome(status: int, out: str, err: str) -> str | None:
    """Assert status 0, or 2 with one error line (the last); return that line."""
    if currently_in_test_context():
        event(f"status {status}")
    context = f"status {status}\n--- stdout\n{out[-2000:]}\n--- stderr\n{err[-2000:]}"
    assert "Traceback" not in out and "Traceback" not in err, context
    assert status in (0, 2), context
    lines = [line for line in err.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith(ERROR)]
    if status == 0:
        assert not errors, context
        return None
    assert len(errors) == 1, context
    assert lines[-1] == errors[0], context
    return errors[0]


def one_line(exc: BaseException) -> None:
    assert "\n" not in str(exc), repr(exc)


# --- 1. simulate --set KEY=VALUE, every config field --------------------------------------


def config_fields(cls: type = RunConfig, prefix: str = "") -> dict[str, Any]:
    """Every leaf field of the run config, dotted (``cmpc.iterations``) -> its type."""
    hints = typing.get_type_hints(cls)
    found: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            found.update(config_fields(typ, f"{prefix}{f.name}."))
        else:
            found[f"{prefix}{f.name}"] = typ
    return found


FIELDS = config_fields()
TABLES = sorted({k.rsplit(".", 1)[0] for k in FIELDS if "." in k})
CONTROLLERS = ("reynolds", "cmpc", "dmpc")

SIM = ["simulate", "basic", "--agents", "6", "--time", "0.6", "--runs", "1"]
"""A tiny closed loop (2 control steps); the MPCs get 2 iterations (SPEED)."""
SPEED = ["--set", "cmpc.iterations=2", "--set", "dmpc.iterations=2"]
QUAD = ["--plant", "quadrotor"]
"""With scenario basic3d: the plant whose fields (plant.quad.*) the point mass ignores."""

# Fields that size the work. A valid value in the middle of their range runs for many
# seconds to hours, and the budget only warns about it (it refuses what does not fit
# in memory): measured on 2 CPU cores, runs=100000 takes 25 s, time=1e5 13 s,
# scenario.agents=100000 9 s, cmpc.iterations=100000 7 s, and 1e13 iterations would
# only be warned about. So their numbers are drawn small (at most the bound here) or
# absurd (at least ABSURD, which no machine's memory check lets through), never in
# between. Iterations and quadrotor substeps size no memory: their absurd values start
# at 2**31, where the jitted loops overflow (a bug found here: they should be refused);
# below that, 1e7 substeps run for minutes without a warning. plant.dt is the other
# way round: a tiny step means many steps, so it is drawn >= 0.01 or <= 1e-13.
SMALL = {
    "scenario.agents": 40,
    "runs": 4,
    "time": 3.0,
    "plant.eta": 100,
    "cmpc.horizon": 8,
    "dmpc.horizon": 8,
    "cmpc.iterations": 8,
    "dmpc.iterations": 8,
    "plant.quad.substeps": 100,
}
ABSURD = {key: 10**13 for key in SMALL} | {
    key: 2**31 for key in ("cmpc.iterations", "dmpc.iterations", "plant.quad.substeps")
}
DT_MIN, DT_ABSURD = 0.01, 1e-13

SPECIAL = [
    "",
    " ",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "+Infinity",
    "-0",
    "-0.0",
    "0",
    "+0",
    "1",
    "2",
    "0.5",
    "1e308",
    "-1e308",
    "1e309",
    "1e-308",
    "5e-324",
    "-5e-324",
    "1.7976931348623157e308",
    "9" * 400,
    "-" + "9" * 400,
    "9" * 5000,  # beyond Python's int-from-text digit limit
    "1_0",
    "0x10",
    "1e",
    ".",
    "1,5",
    "true",
    "false",
    "True",
    "YES",
    "no",
    "on",
    "none",
    "null",
    "[]",
    "[1, 2]",
    "[1.5, 'a']",
    "{}",
    "{a = 1}",
    '"quoted"',
    "'x'",
    "1 2",
    "1\n2",
    "\x00",
    "é",
    "\u0661\u0662",  # Arabic-Indic 12: int() and float() accept Unicode digits
    "\udcff",  # a lone surrogate, as undecodable argv bytes become
    "-",
    "=",
    "=1",
    "./x.py",
]


def _toml_item(x: Any) -> str:
    return json.dumps(x) if isinstance(x, str) else repr(x)


VALUES = st.one_of(
    st.sampled_from(SPECIAL),
    st.integers(-5, 50).map(str),
    st.integers().map(str),
    st.floats(-10, 10).map(repr),
    st.floats().map(repr),
    st.floats(width=32).map(lambda x: f"{x:g}"),
    st.booleans().map(str),
    st.text(max_size=12),
    st.lists(st.integers() | st.floats() | st.booleans() | st.text(max_size=3), max_size=3).map(
        lambda xs: "[" + ", ".join(map(_toml_item, xs)) + "]"
    ),
)


def _number(text: str, typ: type) -> float | None:
    """The value a field of type ``typ`` would parse ``text`` as (None: not a number)."""
    try:
        value = int(text.strip()) if typ is int else float(text.strip())
    except ValueError:
        return None
    try:
        return float(value)
    except OverflowError:  # an int beyond float range
        return math.inf if value > 0 else -math.inf


def affordable(key: str, text: str) -> bool:
    """False for a valid-looking size of ``key`` that would run for a long time."""
    x = _number(text, FIELDS.get(key, float))
    if x is None or math.isnan(x):
        return True
    if key == "plant.dt":
        return x >= DT_MIN or x <= DT_ABSURD
    if key in SMALL:
        return x <= SMALL[key] or x >= ABSURD[key]
    return True


WORDS = {
    "scenario.name": ["basic", "predator", "basic3d", "nope"],
    "scenario.module": [""],
    "plant.kind": ["point", "quadrotor"],
    "plant.quad.omega_r": ["signed", "sum"],
    "controller": [*CONTROLLERS, "dnc"],
    "model": [""],
    "rule": list(RULES),
    "penalty_form": list(PENALTY_FORMS),
    "predator_model": ["pursuit", "constant_velocity"],
    "predator_centroid": ["sensed", "flock"],
    "gradient": ["analytic", "autodiff"],
}
"""Words a string field knows (the rest of its values are random text)."""


def typed(key: str) -> st.SearchStrategy[str]:
    """Text of a plausible value of the field's own type: mostly valid runs."""
    typ = FIELDS.get(key)
    hi = SMALL.get(key, 100)
    if typ is bool:
        return st.sampled_from(["true", "false", "1", "0", "yes", "NO"])
    if typ is int:
        return st.integers(-3, min(50, int(hi))).map(str)
    if typ is float:
        return st.floats(-10, hi).map(repr) | st.sampled_from(["0", "1e-9", "-0.0", "1e6"])
    words = WORDS.get(key) or WORDS.get(key.rsplit(".", 1)[-1]) or ["", "x"]
    return st.sampled_from(words)


def values_for(key: str) -> st.SearchStrategy[str]:
    """Text for ``--set key=TEXT``: any type, bounded where it sizes the work."""
    extra = [typed(key)] * 3
    if key in SMALL:
        hi = SMALL[key]
        extra += [
            st.integers(-3, int(hi)).map(str),
            st.integers(min_value=int(ABSURD[key])).map(str),
            st.floats(0, hi).map(repr),
        ]
    if key == "plant.dt":
        extra += [st.floats(DT_MIN, 10).map(repr), st.floats(-1, DT_ABSURD).map(repr)]
    return st.one_of(*extra, VALUES).filter(lambda v: affordable(key, v))


NOT_FIELDS = [*TABLES, "scenario.agents.x", "nope", "", "scenario..agents", "runs ", "RUNS"]
"""Keys that are no field: tables, too deep, empty, typos (the CLI strips spaces)."""


@st.composite
def overrides(draw: st.DrawFn) -> list[str]:
    """One or two ``KEY=VALUE`` items of distinct fields; now and then a key that is no
    field."""
    keys = draw(st.lists(st.sampled_from(sorted(FIELDS)), min_size=1, max_size=2, unique=True))
    if draw(st.integers(0, 9)) == 0:
        keys[-1] = draw(st.sampled_from(NOT_FIELDS))
    return [f"{k}={draw(values_for(k.strip()))}" for k in keys]


def _simulate(
    controller: str, items: list[str], quiet: bool, out: str, quad: bool = False
) -> list[str]:
    argv = [*SIM, "--controller", controller, *SPEED, "--out", out]
    if quad:
        argv = [*argv[:1], "basic3d", *argv[2:], *QUAD]
    for item in items:
        argv += ["--set", item]
    return argv + (["--quiet"] if quiet else [])


def test_the_fuzzed_fields_are_the_config_s():
    assert len(FIELDS) > 90
    assert {"scenario.agents", "plant.quad.substeps", "cmpc.iterations", "dmpc.r"} <= set(FIELDS)
    assert {FIELDS[k] for k in FIELDS} <= {int, float, bool, str}
    for key in SMALL:
        assert key in FIELDS


@pytest.mark.parametrize(
    "value",
    ["nan", "[1, 2]", "\u00e9", "9" * 400, "-1e308"],
    ids=["nan", "list", "unicode", "int-beyond-float", "-1e308"],
)
def test_every_field_with_junk_runs_or_fails_in_one_line(value):
    """Each field once with junk of each kind (a fuzzed example sees one or two);
    every field that breaks the rule is listed."""
    broken = []
    for key in FIELDS:
        with tempfile.TemporaryDirectory() as tmp:
            argv = _simulate("reynolds", [f"{key}={value}"], True, f"{tmp}/out")
            try:
                check_outcome(*run_cli(argv))
            except Exception as exc:  # an assertion, or what escaped main
                broken.append(f"--set {key}={value[:12]!r}: {type(exc).__name__}: {exc}"[:300])
    assert not broken, "\n".join(broken)


@budget(80)
@given(
    controller=st.sampled_from(CONTROLLERS),
    items=overrides(),
    quiet=st.booleans(),
    quad=st.integers(0, 2).map(lambda i: i == 0),
)
def test_simulate_with_random_settings_runs_or_fails_in_one_line(controller, items, quiet, quad):
    # A third of the settings of the quadrotor's fields run on it (basic3d).
    quad = quad and any(item.startswith("plant.quad.") for item in items)
    with tempfile.TemporaryDirectory() as tmp:
        status, out, err = run_cli(_simulate(controller, items, quiet, f"{tmp}/out", quad))
        check_outcome(status, out, err)
        if status == 0:
            assert (Path(tmp) / "out" / "trajectories.npz").is_file()


# Crashes this file found (issue #17 follow-up): each a traceback where a run, or status
# 2 and one line, was due. Kept as fixed cases, so that each shows until it is fixed.
HUGE = "9" * 400  # an integer beyond float range
FOUND = [
    # OverflowError in core/budget.py: the estimate multiplies the int as a float.
    pytest.param("reynolds", [f"runs={HUGE}"], id="runs-beyond-float"),
    pytest.param("reynolds", [f"scenario.agents={HUGE}"], id="agents-beyond-float"),
    pytest.param("reynolds", [f"plant.eta={HUGE}"], id="eta-beyond-float"),
    pytest.param("cmpc", [f"cmpc.horizon={HUGE}"], id="cmpc-horizon-beyond-float"),
    pytest.param("dmpc", [f"dmpc.iterations={HUGE}"], id="dmpc-iterations-beyond-float"),
    # OverflowError in RunConfig.control_steps: time / control_dt is inf.
    pytest.param("reynolds", ["time=1e308"], id="time-1e308"),
    # ValueError "need at least one control step, got 0" from run_closed_loop.
    pytest.param("reynolds", ["time=1e-308"], id="time-1e-308"),
    pytest.param("reynolds", ["plant.dt=1e15"], id="dt-1e15"),
    # ValueError from spatial/metrics.py, after the whole closed loop has run.
    pytest.param("reynolds", ["scenario.dpred_min=-1"], id="dpred-min-negative"),
    pytest.param("reynolds", ["scenario.target_radius=-1"], id="target-radius-negative"),
    # ValueError "high - low < 0" from numpy's rng.uniform in scenarios/sampling.py.
    pytest.param("reynolds", ["scenario.vel_high=-0"], id="vel-high-minus-zero"),
    # OverflowError from JAX: a loop length beyond int32 in controllers/solver.py (after
    # a long-run warning) and plants/quadrotor.py (basic3d, quadrotor; no warning).
    pytest.param("cmpc", ["cmpc.iterations=2147483648"], id="cmpc-iterations-2-31"),
    pytest.param("reynolds", ["plant.quad.substeps=2147483648"], id="quad-substeps-2-31"),
    # ZeroDivisionError in costs/gradients.py: 1 / r**2 with r**2 == 0.0.
    pytest.param("cmpc", ["cmpc.r=1e-200"], id="cmpc-r-tiny"),
    pytest.param("dmpc", ["dmpc.r=1e-200"], id="dmpc-r-tiny"),
]


@pytest.mark.parametrize(("controller", "items"), FOUND)
def test_settings_that_crashed_run_or_fail_in_one_line(controller, items):
    quad = any(item.startswith("plant.quad.") for item in items)
    with tempfile.TemporaryDirectory() as tmp:
        check_outcome(*run_cli(_simulate(controller, items, True, f"{tmp}/out", quad)))


# --- byte mutations -----------------------------------------------------------------------

EDITS = st.lists(
    st.tuples(
        st.sampled_from(("flip", "set", "insert", "delete", "truncate")),
        st.floats(0, 1),
        st.binary(min_size=1, max_size=8),
    ),
    min_size=1,
    max_size=4,
)


def apply_edits(raw: bytes, edits: list[tuple[str, float, bytes]]) -> bytes:
    """``raw`` with each edit applied at its relative position."""
    b = bytearray(raw)
    for kind, where, payload in edits:
        i = min(int(where * len(b)), max(len(b) - 1, 0))
        if kind == "flip" and b:
            b[i] ^= 1 << (payload[0] % 8)
        elif kind == "set":
            b[i : i + len(payload)] = payload
        elif kind == "insert":
            b[i:i] = payload
        elif kind == "delete":
            del b[i : i + len(payload)]
        elif kind == "truncate":
            del b[i:]
    return bytes(b)


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.sampled_from([0, -1, 1, 2**31, 2**63, 10**400])
    | st.floats()
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)


def _paths(node: Any, here: tuple = ()) -> list[tuple]:
    """Every path (keys and indices) into a JSON document, the root first."""
    found = [here]
    if isinstance(node, dict):
        for k, v in node.items():
            found += _paths(v, (*here, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:4]):
            found += _paths(v, (*here, i))
    return found


@st.composite
def json_mutation(draw: st.DrawFn, doc: Any) -> Any:
    """``doc`` (a deep copy) with one node replaced by random JSON, or deleted."""
    doc = json.loads(json.dumps(doc))
    path = draw(st.sampled_from(_paths(doc)[1:] or [()]))
    if not path:
        return draw(JSON_VALUES)
    parent = doc
    for p in path[:-1]:
        parent = parent[p]
    if draw(st.integers(0, 4)) == 0:
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(JSON_VALUES)
    return doc


def dumps(doc: Any) -> bytes:
    return json.dumps(doc, indent=1).encode()


# --- 2. model folders -------------------------------------------------------------------


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    """Folders of an untrained DNN and LSTM model (paths: short in a failure report)."""
    root = tmp_path_factory.mktemp("fuzz-models")
    return {arch: save_model(root / arch, make_model(arch)) for arch in ("dnn", "lstm")}


def _files(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in (META_FILE, WEIGHTS_FILE)}


def _header_mutation(draw: st.DrawFn, raw: bytes) -> bytes:
    """The safetensors ``raw`` with its JSON header mutated (lengths kept consistent)."""
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    new = json.dumps(draw(json_mutation(header))).encode()
    if draw(st.booleans()):
        new += b" " * (-len(new) % 8)
    return struct.pack("<Q", len(new)) + new + raw[8 + n :]


@st.composite
def model_files(draw: st.DrawFn, files: dict[str, bytes]) -> dict[str, bytes]:
    """A model folder's files with one (or both) damaged: random, byte-edited, or
    structurally mutated; damaged weights usually get a matching SHA-256 in model.json
    so that the weights parser, not the hash check, meets them."""
    meta, weights = files[META_FILE], files[WEIGHTS_FILE]
    target = draw(st.sampled_from(("meta", "weights", "both")))
    if target in ("meta", "both"):
        how = draw(st.sampled_from(("random", "edits", "json", "json")))
        if how == "random":
            meta = draw(st.binary(max_size=3000) | st.text(max_size=300).map(str.encode))
        elif how == "edits":
            meta = apply_edits(meta, draw(EDITS))
        else:
            meta = dumps(draw(json_mutation(json.loads(meta))))
    if target in ("weights", "both"):
        how = draw(st.sampled_from(("random", "edits", "header", "header")))
        if how == "random":
            weights = draw(st.binary(max_size=600))
            if draw(st.booleans()):  # a plausible header length in front
                weights = struct.pack("<Q", draw(st.integers(0, 2**64 - 1))) + weights
        elif how == "edits":
            weights = apply_edits(weights, draw(EDITS))
        else:
            weights = _header_mutation(draw, weights)
        if draw(st.integers(0, 3)) > 0:
            try:
                doc = json.loads(meta)
                doc["weights_sha256"] = hashlib.sha256(weights).hexdigest()
                meta = dumps(doc)
            except (ValueError, TypeError, KeyError, IndexError):
                pass  # model.json is broken too: nothing to rehash
    return {META_FILE: meta, WEIGHTS_FILE: weights}


@budget(60)
@given(data=st.data(), arch=st.sampled_from(("dnn", "lstm")))
@example(data=None, arch="dnn").via("the sound model: a valid run")
def test_damaged_model_files_load_or_fail_in_one_line(models, data, arch):
    files = _files(models[arch])
    if data is not None:
        files = data.draw(model_files(files))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "model"
        folder.mkdir()
        for name, raw in files.items():
            (folder / name).write_bytes(raw)
        try:
            load_model(folder)
        except (FileFormatError, ConfigError) as exc:
            one_line(exc)
        argv = [*SIM, "--controller", "dnc", "--model", str(folder), "--out", f"{tmp}/out"]
        status, out, err = run_cli([*argv, "--quiet"])
        check_outcome(status, out, err)
        if data is None:
            assert status == 0, err


# --- 3. trajectory files ------------------------------------------------------------------


@pytest.fixture(scope="module", params=["full", "every2"])
def trajectory(tmp_path_factory, request) -> Path:
    """The ``trajectories.npz`` of a tiny simulate: every time step, or every second
    one (a thinned record, with its ``time_steps`` member)."""
    out = tmp_path_factory.mktemp("fuzz-traj") / "run"
    record = ["--set", "record.every=2"] if request.param == "every2" else []
    status, _, err = run_cli([*SIM, "--seed", "3", "--out", str(out), "--quiet", *record])
    assert status == 0, err
    return out / "trajectories.npz"


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _filled(shape: tuple[int, ...], dtype: str, fill: float) -> np.ndarray:
    with np.errstate(all="ignore"):
        return np.full(shape, fill).astype(dtype)


SMALL_ARRAYS = st.builds(
    _filled,
    st.lists(st.integers(0, 4), max_size=5).map(tuple),
    st.sampled_from(["<f4", "<f8", ">f8", "<f2", "<i4", "|b1", "<U3", "<c8"]),
    st.sampled_from([0.0, 1.5, -1.0, np.inf, np.nan, 1e38]),
)


@st.composite
def member_mutation(draw: st.DrawFn, raw: bytes) -> bytes:
    """The archive ``raw`` rebuilt (consistent CRCs) with one member changed: its npy
    bytes edited, a random small array, removed, or (meta) its JSON mutated."""
    members = unzip(raw)
    name = draw(st.sampled_from(sorted(members)))
    how = draw(st.sampled_from(("edits", "array", "drop", "json", "json")))
    if how == "json" and name == "meta.npy":
        text = str(np.load(io.BytesIO(members[name]), allow_pickle=False))
        members[name] = _npy(np.array(json.dumps(draw(json_mutation(json.loads(text))))))
    elif how == "array":
        members[name] = _npy(draw(SMALL_ARRAYS))
    elif how == "drop":
        del members[name]
    else:
        members[name] = apply_edits(members[name], draw(EDITS))
    return rezip(members, draw(st.sampled_from((zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED))))


def unzip(raw: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(raw)) as zf:
        return {name: zf.read(name) for name in zf.namelist()}


def rezip(members: dict[str, bytes], method: int = zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", method) as zf:
        for key, value in members.items():
            zf.writestr(key, value)
    return buf.getvalue()


@st.composite
def trajectory_bytes(draw: st.DrawFn, raw: bytes) -> bytes:
    how = draw(st.sampled_from(("random", "edits", "edits", "member", "member", "member")))
    if how == "random":
        head = draw(st.sampled_from((b"", b"PK\x03\x04", b"PK\x05\x06", b"\x93NUMPY")))
        return head + draw(st.binary(max_size=2000))
    if how == "edits":
        return apply_edits(raw, draw(EDITS))
    return draw(member_mutation(raw))


def _write_trajectory(tmp: str, raw: bytes) -> Path:
    folder = Path(tmp) / "run"
    folder.mkdir()
    (folder / "trajectories.npz").write_bytes(raw)
    return folder


@budget(200)
@given(data=st.data())
def test_damaged_trajectory_files_load_or_fail_in_one_line(trajectory, data):
    raw = data.draw(trajectory_bytes(trajectory.read_bytes()))
    with tempfile.TemporaryDirectory() as tmp:
        folder = _write_trajectory(tmp, raw)
        try:
            load_trajectory(folder / "trajectories.npz")
        except FileFormatError as exc:
            one_line(exc)


@budget(12)
@given(data=st.data())
@example(data=None).via("the sound file: a valid animation")
def test_animate_of_damaged_trajectory_files_runs_or_fails_in_one_line(trajectory, data):
    raw = trajectory.read_bytes()
    if data is not None:
        raw = data.draw(trajectory_bytes(raw))
    with tempfile.TemporaryDirectory() as tmp:
        folder = _write_trajectory(tmp, raw)
        status, out, err = run_cli(["animate", str(folder), "--out", f"{tmp}/x.gif", "--quiet"])
        check_outcome(status, out, err)
        if data is None:
            assert status == 0, err


def test_a_trajectory_with_an_unbalanced_npy_header_fails_in_one_line(trajectory):
    """Found: numpy's npy header parser raises tokenize.TokenError for an unbalanced
    bracket, which load_trajectory let through (a traceback from animate)."""
    members = unzip(trajectory.read_bytes())
    members["pos.npy"] = members["pos.npy"].replace(b"'shape': (", b"'shape': ((", 1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = _write_trajectory(tmp, rezip(members))
        with pytest.raises(FileFormatError) as info:
            load_trajectory(folder / "trajectories.npz")
        one_line(info.value)
        status, out, err = run_cli(["animate", str(folder), "--out", f"{tmp}/x.gif", "--quiet"])
        assert check_outcome(status, out, err) is not None


# --- 4. dataset stores ------------------------------------------------------------------


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """A tiny dataset store: 2 runs in 2 chunks of 1, with integrity records."""
    path = tmp_path_factory.mktemp("fuzz-store") / "store"
    argv = ["generate", "basic", "--agents", "6", "--runs", "2", "--chunk-runs", "1"]
    status, _, err = run_cli([*argv, "--time", "0.6", "--seed", "1", "--out", str(path), "--quiet"])
    assert status == 0, err
    return path


def chunk_files(store: Path) -> list[str]:
    """Store-relative paths of every chunk file (``labels/c/0/0/0/0``, ``done/c/1``)."""
    return sorted(str(p.relative_to(store)) for p in store.glob("*/c/**/*") if p.is_file())


def test_the_fuzzed_store_has_the_files_expected(store):
    files = chunk_files(store)
    arrays = {f.split("/")[0] for f in files}
    assert {"features", "labels", "pos", "vel", "target", "integrity", "done"} <= arrays
    assert {f.split("/")[2] for f in files} == {"0", "1"}  # two chunks


def record_meaning(raw: bytes) -> Any:
    """What verify reads from a chunk's integrity record: per array its file's size and
    digest, or None for an array stored without a file (its digest bytes are unused)."""
    if len(raw) != len(ARRAYS) * ENTRY:
        return raw
    entries = [raw[i : i + ENTRY] for i in range(0, len(raw), ENTRY)]
    return [None if int.from_bytes(e[:8], "little") == ABSENT else e for e in entries]


@st.composite
def chunk_damage(draw: st.DrawFn, store: Path) -> tuple[str, bytes]:
    """One chunk file of ``store`` and new bytes for it."""
    name = draw(st.sampled_from(chunk_files(store)))
    raw = (store / name).read_bytes()
    how = draw(st.sampled_from(("random", "edits", "edits", "truncate", "same")))
    if how == "random":
        return name, draw(st.binary(max_size=len(raw) + 64))
    if how == "truncate":
        return name, raw[: draw(st.integers(0, max(len(raw) - 1, 0)))]
    if how == "same":
        return name, raw
    return name, apply_edits(raw, draw(EDITS))


def _read(ds: Any, array: str) -> bool:
    """Read ``ds.<array>[:]``: True if it was read, False for a FileFormatError."""
    try:
        values = getattr(ds, array)[:]
    except FileFormatError as exc:
        one_line(exc)
        return False
    assert isinstance(values, np.ndarray)
    return True


@budget(60)
@given(data=st.data())
def test_a_damaged_chunk_is_named_by_verify_and_refused_on_read(store, data):
    name, raw = data.draw(chunk_damage(store))
    array, chunk = name.split("/")[0], int(name.split("/")[2])
    original = (store / name).read_bytes()
    if array == "integrity":  # the unused digest of an absent file may change unnoticed
        changed = record_meaning(raw) != record_meaning(original)
    else:
        changed = raw != original
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "store"
        shutil.copytree(store, copy)
        (copy / name).write_bytes(raw)

        status, out, err = run_cli(["dataset", "info", str(copy), "--verify"])
        line = check_outcome(status, out, err)
        damaged = [x for x in out.splitlines() if x.startswith("damaged")]
        if array == "done":
            # A marker that is not exactly b"\x01" means "not finished": the chunk is
            # not verified but redone by the same generate command.
            assert status == 0 and not damaged, out + err
            assert ("[INCOMPLETE]" in out) == changed, out
        elif not changed:
            assert status == 0 and not damaged, out + err
        else:
            assert status == 2, out + err
            named = [x for x in damaged if f" chunk {chunk} (" in x]
            assert named, out
            if array != "integrity":  # a damaged record may misname any of its files
                assert any(x.startswith(f"damaged   {array} chunk {chunk} (") for x in named)
            assert f"chunk {chunk} (" in line

        try:
            ds = open_dataset(copy)
        except FileFormatError as exc:
            one_line(exc)
            return
        read = {a: _read(ds, a) for a in ("labels", "features")}
        if array in ("pos", "vel", "target"):
            read[array] = _read(ds, array)
        if not changed or array == "done":
            assert all(read.values()), read
        elif array != "integrity":  # a damaged record may stop a read of any array
            # The damaged file stops its array's read, and no other.
            assert read == {a: a != array for a in read}, (name, read)
