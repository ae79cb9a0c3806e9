"""CMPC training data: store layout, identity across workers / Ray, kill and resume, errors."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import require
from neuroflock.api import simulate
from neuroflock.commands.cli import main
from neuroflock.core.config import RunConfig, ScenarioConfig
from neuroflock.core.errors import ConfigError, FileFormatError, NeuroflockError
from neuroflock.core.state import FlockState
from neuroflock.learning.features import encode
from neuroflock.scenarios import get_scenario
from neuroflock.workflows.dataset import generation, reader
from neuroflock.workflows.dataset.generation import generate
from neuroflock.workflows.dataset.layout import ARRAYS
from neuroflock.workflows.dataset.reader import open_dataset

# 3 runs in chunks of 2: the second chunk is short (padded to the batch shape).
_BASE = RunConfig(
    scenario=ScenarioConfig(name="basic", agents=8), controller="cmpc", runs=3, time=3.0, seed=1
)
CFG = dataclasses.replace(_BASE, cmpc=dataclasses.replace(_BASE.cmpc, iterations=5, horizon=2))
CHUNK = 2
ARGV = [
    "generate",
    "basic",
    "--runs",
    "3",
    "--agents",
    "8",
    "--time",
    "3",
    "--seed",
    "1",
    "--set",
    "cmpc.iterations=5",
    "--set",
    "cmpc.horizon=2",
    "--chunk-runs",
    str(CHUNK),
    "--quiet",
]


def _cache_dir() -> str:
    return jax.config.jax_compilation_cache_dir


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted single-process store of CFG."""
    return generate(CFG, tmp_path_factory.mktemp("ref") / "data", chunk_runs=CHUNK, progress=False)


def _chunk_files(path: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(path)): p.read_bytes()
        for p in sorted(path.rglob("*"))
        if p.is_file() and "/c/" in str(p.relative_to(path)) + "/"
    }


def assert_same_store(a: Path, b: Path) -> None:
    da, db = open_dataset(a), open_dataset(b)
    assert da.complete and db.complete
    assert da.layout == db.layout
    for name in ARRAYS:
        x, y = getattr(da, name)[:], getattr(db, name)[:]
        assert x.shape == y.shape, name
        assert np.array_equal(x, y), name
    # same chunks, same bytes (compression is deterministic)
    assert _chunk_files(a) == _chunk_files(b)


def test_store_layout_and_api(reference):
    ds = open_dataset(reference)
    r, k, n, d = 3, CFG.control_steps, 8, 2
    assert k == 10
    assert ds.complete and ds.chunks_done.tolist() == [True, True]
    assert ds.features.shape == (r, k, n, 24)
    assert ds.labels.shape == (r, k, n, d)
    assert ds.pos.shape == ds.vel.shape == (r, k + 1, n, d)
    assert ds.pred_pos.shape == ds.pred_vel.shape == (r, k + 1, 0, d)
    assert ds.obstacles.shape == (r, 0, 6) and ds.target.shape == (r, d)
    for name in ARRAYS:
        a = getattr(ds, name)[:]
        assert a.dtype == np.float32 and not np.isnan(a).any(), name
    assert ds.config == CFG
    m = ds.meta
    assert m["encoding"] == "relative" and m["neighbors"] == 5 and m["feature_size"] == 24
    assert m["predator_model"] == CFG.cmpc.predator_model
    assert m["seeds"]["seed"] == 1 and m["seeds"]["runs"] == [0, 1, 2]
    assert ds.seeds == [(1, 0), (1, 1), (1, 2)]
    assert m["counts"] == {
        "runs": 3,
        "control_steps": 10,
        "agents": 8,
        "samples": 240,
        "chunks": 2,
        "chunk_runs": 2,
    }
    assert m["config"]["cmpc"]["iterations"] == 5 and m["version"]
    assert "git_commit" in m
    labels = ds.labels[:]
    assert np.all(np.linalg.norm(labels, axis=-1) <= CFG.plant.amax * (1 + 1e-6))
    x, y = ds.load_samples()
    assert x.shape == (240, 24) and y.shape == (240, 2)
    np.testing.assert_array_equal(y, labels.reshape(-1, 2))


def test_stored_data_is_the_cmpc_closed_loop(reference):
    """Labels are the applied accelerations, states the closed loop at control steps."""
    ds = open_dataset(reference)
    # chunk 0 is one batch of runs 0..1: simulate the same batch
    traj = simulate(dataclasses.replace(CFG, runs=2)).trajectory
    np.testing.assert_array_equal(ds.labels[0:2], traj.acc)
    np.testing.assert_array_equal(ds.pos[0:2], traj.control_pos())
    np.testing.assert_array_equal(ds.vel[0:2], traj.control_vel())
    # chunk 1 (run 2) was padded to the batch shape; its flock does not depend on that
    alone = simulate(dataclasses.replace(CFG, runs=1, first_run=2)).trajectory
    np.testing.assert_allclose(ds.labels[2:3], alone.acc, atol=1e-5)
    np.testing.assert_allclose(ds.pos[2:3], alone.control_pos(), atol=1e-5)


def test_execution_encoder_gives_the_stored_features(reference):
    ds = open_dataset(reference)
    scen = get_scenario("basic")
    feats = ds.features[:]
    for k in (0, 4, CFG.control_steps - 1):
        state = FlockState(
            pos=jnp.asarray(ds.pos[:, k]),
            vel=jnp.asarray(ds.vel[:, k]),
            pred_pos=jnp.asarray(ds.pred_pos[:, k]),
            pred_vel=jnp.asarray(ds.pred_vel[:, k]),
            pred_acc=jnp.zeros((3, 0, 2)),
            obstacles=jnp.asarray(ds.obstacles[:]),
            target=jnp.asarray(ds.target[:]),
        )
        np.testing.assert_array_equal(np.asarray(encode(state, scen, "relative")), feats[:, k])
    # the trajectories let features be recomputed with the other encoding
    absolute = ds.encode("absolute")
    np.testing.assert_array_equal(absolute[..., :2], ds.pos[:, :-1])
    np.testing.assert_array_equal(ds.encode("relative"), feats)


def test_two_workers_make_the_same_store(reference, tmp_path):
    out = generate(CFG, tmp_path / "w2", chunk_runs=CHUNK, workers=2, progress=False)
    assert_same_store(reference, out)


@pytest.mark.slow  # 30-75 s on 2 cores; two other cluster tests keep Ray in the default run
def test_ray_local_cluster_makes_the_same_store(reference, tmp_path):
    """``generate --ray local`` in a fresh process (Ray keeps its authentication state
    per process: one that met another cluster before cannot start a clean one) with
    Ray's default token authentication, HOME moved so its token stays in tmp_path."""
    require("ray")
    out = tmp_path / "ray"
    home = tmp_path / "home"
    home.mkdir()
    env = {**os.environ, "HOME": str(home), "NEUROFLOCK_JAX_CACHE": _cache_dir()}
    env.pop("RAY_ADDRESS", None)
    script = (
        "import sys\nfrom neuroflock.commands.cli import main\n"
        f"sys.exit(main({[*ARGV, '--ray', 'local', '--out', str(out)]!r}))\n"
    )
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert_same_store(reference, out)


def test_killed_run_resumes_to_the_identical_store(reference, tmp_path, monkeypatch):
    out = tmp_path / "killed"
    sentinel = tmp_path / "chunk1-written"
    # The child writes chunk 0 and its marker, then chunk 1's arrays, and is SIGKILLed
    # before chunk 1's marker: a done chunk to keep and an unmarked one to redo.
    script = textwrap.dedent(
        f"""
        import sys, time
        import neuroflock.workflows.dataset.store as d
        mark = d.mark_done
        def slow_mark(group, chunk):
            if chunk == 1:
                open({str(sentinel)!r}, "w").close()
                time.sleep(600)
            mark(group, chunk)
        d.mark_done = slow_mark
        from neuroflock.commands.cli import main
        sys.exit(main({[*ARGV, "--out", str(out)]!r}))
        """
    )
    env = {**os.environ, "NEUROFLOCK_JAX_CACHE": _cache_dir()}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not sentinel.exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the child never reached chunk 1"
            time.sleep(0.05)
        assert (out / "done" / "c" / "0").is_file()  # chunk 0 is marked done
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    partial = open_dataset(out)
    assert not partial.complete and partial.chunks_done.tolist() == [True, False]
    assert not np.isnan(partial.features[2:3]).any()  # chunk 1's data, unmarked
    assert "INCOMPLETE" in _info_text(out)

    computed = []
    original = generation.compute_chunk

    def spy(cfg, chunk, *args, **kwargs):
        computed.append(chunk)
        return original(cfg, chunk, *args, **kwargs)

    monkeypatch.setattr(generation, "compute_chunk", spy)
    monkeypatch.setenv("NEUROFLOCK_JAX_CACHE", _cache_dir())
    assert main([*ARGV, "--out", str(out)]) == 0  # the same command again
    assert computed == [1]
    assert_same_store(reference, out)
    assert not list(out.rglob("*.partial"))
    computed.clear()
    assert main([*ARGV, "--out", str(out)]) == 0  # complete: nothing to do
    assert computed == []


def _info_text(path: Path) -> str:
    from neuroflock.commands.data import format_info

    return format_info(open_dataset(path).info())


def test_store_of_another_config_is_refused(reference, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(reference, out)
    other = dataclasses.replace(CFG, cmpc=dataclasses.replace(CFG.cmpc, iterations=6))
    with pytest.raises(FileFormatError, match=r"different config \(cmpc\.iterations: 5 -> 6\)"):
        generate(other, out, chunk_runs=CHUNK, progress=False)
    with pytest.raises(FileFormatError, match="encoding: 'relative' -> 'absolute'"):
        generate(CFG, out, chunk_runs=CHUNK, encoding="absolute", progress=False)
    with pytest.raises(FileFormatError, match="chunk_runs: 2 -> 1"):
        generate(CFG, out, chunk_runs=1, progress=False)
    capsys.readouterr()
    argv = [a if a != "cmpc.iterations=5" else "cmpc.iterations=6" for a in ARGV]
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"neuroflock: error: {out} was made with a different config (")
    assert "cmpc.iterations: 5 -> 6" in err and err.count("\n") == 1
    assert_same_store(reference, out)  # untouched


def test_dataset_info_prints_counts(reference, capsys):
    assert main(["dataset", "info", str(reference)]) == 0
    text = capsys.readouterr().out
    assert "runs 3, control steps 10, agents 8, samples 240" in text
    assert "2/2 done" in text and "seed 1, runs 0..2" in text
    assert "relative encoding" in text and "at the amax bound" in text
    assert main(["dataset", "info", str(reference), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["counts"]["samples"] == 240 and info["complete"] is True
    assert info["shapes"]["features"] == [3, 10, 8, 24]
    lab = info["labels"]
    y = open_dataset(reference).labels[:].reshape(-1, 2)
    np.testing.assert_allclose(lab["mean"], y.mean(0), atol=1e-5)
    np.testing.assert_allclose(lab["sd"], y.std(0), atol=1e-5)
    np.testing.assert_allclose(lab["max"], y.max(0))
    assert 0.0 <= lab["at_bound_fraction"] <= 1.0


def _foreign_stores(tmp_path: Path, reference: Path) -> dict[str, Path]:
    import zarr

    stores = {"missing": tmp_path / "nothing-here"}
    (tmp_path / "text").mkdir()
    (tmp_path / "text" / "notes.txt").write_text("hello")
    stores["text"] = tmp_path / "text"
    zarr.open_group(str(tmp_path / "zarr"), mode="w", zarr_format=3).attrs["x"] = 1
    stores["zarr"] = tmp_path / "zarr"
    shutil.copytree(reference, tmp_path / "garbled")
    (tmp_path / "garbled" / "zarr.json").write_bytes(b"\x00\xff not json")
    stores["garbled"] = tmp_path / "garbled"
    shutil.copytree(reference, tmp_path / "damaged")
    shutil.rmtree(tmp_path / "damaged" / "features")
    stores["damaged"] = tmp_path / "damaged"
    (tmp_path / "file").write_text("x")
    stores["file"] = tmp_path / "file"
    return stores


def test_foreign_or_corrupt_store_is_a_one_line_error(reference, tmp_path, capsys):
    for label, path in _foreign_stores(tmp_path, reference).items():
        with pytest.raises(FileFormatError):
            open_dataset(path)
        capsys.readouterr()
        assert main(["dataset", "info", str(path)]) == 2, label
        err = capsys.readouterr().err
        assert err.startswith("neuroflock: error: ") and err.count("\n") == 1, (label, err)
        if label != "missing":
            assert main([*ARGV, "--out", str(path)]) == 2, label
            err = capsys.readouterr().err
            assert err.startswith("neuroflock: error: ") and err.count("\n") == 1, (label, err)
    assert (tmp_path / "text" / "notes.txt").read_text() == "hello"  # never overwritten


def test_missing_ray_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(NeuroflockError, match=r"pip install 'neuroflock\[cluster\]'"):
        generate(CFG, tmp_path / "d", ray_address="local", progress=False)
    assert not (tmp_path / "d").exists()


def test_bad_settings_are_config_errors(tmp_path):
    for kwargs in ({"workers": 0}, {"chunk_runs": 0}, {"encoding": "polar"}):
        with pytest.raises(ConfigError):
            generate(CFG, tmp_path / "d", progress=False, **kwargs)
    few = dataclasses.replace(CFG, scenario=dataclasses.replace(CFG.scenario, agents=5))
    with pytest.raises(ConfigError, match="at least 6"):
        generate(few, tmp_path / "d", progress=False)
    assert main([*ARGV, "--controller", "dmpc", "--out", str(tmp_path / "d")]) == 2
    assert not (tmp_path / "d").exists()


def test_a_failed_fingerprint_is_said_and_recorded(reference, monkeypatch, capsys):
    """A store whose fingerprint cannot be computed: a warning names the store and the
    reason, which the dataset's meta and a model's provenance keep (was: None, unsaid)."""
    from neuroflock.workflows.train.config import TrainConfig
    from neuroflock.workflows.train.fit import provenance

    def broken(self):
        raise OSError("marker unreadable")

    monkeypatch.setattr(reader.Dataset, "fingerprint", broken)
    ds = open_dataset(reference)
    err = capsys.readouterr().err
    assert f"cannot fingerprint {reference}" in err and "marker unreadable" in err
    assert ds.meta["fingerprint"] is None
    assert ds.meta["fingerprint_error"] == "OSError: marker unreadable"
    prov = provenance(ds.meta, TrainConfig(), 1.0)
    assert prov["dataset_fingerprint"] is None
    assert prov["dataset_fingerprint_error"] == "OSError: marker unreadable"
