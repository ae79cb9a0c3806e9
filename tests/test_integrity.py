"""Damaged datasets and concurrent writers (issue #17): integrity records, --verify,
repair by the same generate command, the output folder's lock, Ray's authentication."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from neuroflock.commands.cli import main
from neuroflock.core.errors import ConfigError, FileFormatError
from neuroflock.core.locks import folder_lock, lock_path
from neuroflock.workflows import pool
from neuroflock.workflows.dataset import generation, integrity
from neuroflock.workflows.dataset.layout import ARRAYS
from neuroflock.workflows.dataset.reader import open_dataset

# 4 runs in 2 chunks of 2, 6 agents, 30 control steps: a store of a few kB.
ARGV = [
    "generate",
    "basic",
    "--agents",
    "6",
    "--runs",
    "4",
    "--chunk-runs",
    "2",
    "--time",
    "3",
    "--seed",
    "1",
    "--quiet",
]
REPAIR = "run the same generate command again"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    """The undamaged store, made once by the CLI; tests damage copies of it."""
    out = tmp_path_factory.mktemp("pristine") / "data"
    assert main([*ARGV, "--out", str(out)]) == 0
    return out


@pytest.fixture
def store(pristine, tmp_path) -> Path:
    out = tmp_path / "data"
    shutil.copytree(pristine, out)
    return out


def all_files(path: Path) -> dict[str, bytes]:
    """Every file of a store, by path relative to it: the store's exact bytes."""
    return {
        str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
    }


def chunk_file(store: Path, array: str, chunk: int) -> Path:
    ndim = {"target": 2, "obstacles": 3, "integrity": 3}.get(array, 4)
    return store / array / "c" / str(chunk) / "/".join(["0"] * (ndim - 1))


def damage(store: Path, how: str, array: str, chunk: int) -> Path:
    f = chunk_file(store, array, chunk)
    assert f.is_file(), f
    data = f.read_bytes()
    if how == "delete":
        f.unlink()
    elif how == "truncate":
        f.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        f.write_bytes(b"")
    elif how == "flip":
        b = bytearray(data)
        b[len(b) // 2] ^= 0x01  # one bit, past the blosc header: a valid-looking frame
        f.write_bytes(bytes(b))
    else:
        raise ValueError(how)
    return f


def one_error_line(err: str) -> str:
    """The CLI's stderr when it fails: exactly one line, the error, no traceback."""
    assert "Traceback" not in err, err
    assert err.count("\n") == 1 and err.startswith("neuroflock: error: "), err
    return err


def run_cli(capsys, argv: list[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.fixture
def computed(monkeypatch) -> list[int]:
    """The chunks generate computes (the real computation, spied on)."""
    calls: list[int] = []
    original = generation.compute_chunk

    def spy(cfg, chunk, *args, **kwargs):
        calls.append(chunk)
        return original(cfg, chunk, *args, **kwargs)

    monkeypatch.setattr(generation, "compute_chunk", spy)
    return calls


# ----------------------------------------------------------------------------- records


def test_every_chunk_file_has_a_recorded_checksum(pristine, capsys):
    """On disk: integrity/c/C/0/0 holds, per array of ARRAYS, the uint64 LE size and
    the blake2b-256 digest of that array's chunk file (2**64-1: none stored)."""
    meta = json.loads((pristine / "zarr.json").read_text())["attributes"]
    assert meta["integrity"] == "blake2b-256"
    for c in (0, 1):
        raw = chunk_file(pristine, "integrity", c).read_bytes()
        assert len(raw) == len(ARRAYS) * 40
        for i, name in enumerate(ARRAYS):
            size = int.from_bytes(raw[i * 40 : i * 40 + 8], "little")
            digest = raw[i * 40 + 8 : (i + 1) * 40]
            f = chunk_file(pristine, name, c)
            if name in ("pred_pos", "pred_vel", "obstacles"):  # empty in basic: no file
                assert not f.exists() and size == 2**64 - 1 and digest == bytes(32)
            else:
                data = f.read_bytes()
                assert size == len(data) > 16, name
                assert digest == hashlib.blake2b(data, digest_size=32).digest(), name
    rc, out, err = run_cli(capsys, ["dataset", "info", str(pristine), "--verify"])
    assert rc == 0 and err == ""
    assert out.splitlines()[-1] == "verified  2 chunks (sizes and checksums): no damage found"
    assert "blake2b-256 checksum of every chunk file" in out
    assert "damaged" not in out and "nan" not in out.lower()


# (how, array, chunk): one file damaged each way; labels and features are what training
# reads, pos what re-encoding reads, integrity the record itself.
DAMAGES = [
    ("delete", "labels", 1),
    ("truncate", "features", 1),
    ("empty", "features", 0),
    ("flip", "labels", 0),
    ("flip", "pos", 1),
    ("delete", "integrity", 1),
]


@pytest.mark.parametrize(("how", "array", "chunk"), DAMAGES)
def test_damaged_chunk_is_found_refused_and_repaired(
    pristine, store, capsys, computed, how, array, chunk
):
    damage(store, how, array, chunk)
    runs = f"chunk {chunk} (runs {2 * chunk}..{2 * chunk + 1})"

    # dataset info --verify: one line per damaged file on stdout, the error line last.
    rc, out, err = run_cli(capsys, ["dataset", "info", str(store), "--verify"])
    assert rc == 2
    lines = out.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"damaged   {array} {runs}: "), out
    line = one_error_line(err)
    assert f"dataset {str(store)!r} is damaged (1 of 2 chunks)" in line
    assert f"{array} {runs}" in line and REPAIR in line
    if how != "delete" or array != "integrity":
        assert str(chunk_file(store, array, chunk).relative_to(store)) in line

    # The training side: reading the damaged runs raises, never NaN nor a crash.
    ds = open_dataset(store)
    assert [(d.array, d.chunk) for d in ds.verify(full=True)] == [(array, chunk)]
    touched = [array] if array in ARRAYS else list(ARRAYS)
    for name in touched:
        with pytest.raises(FileFormatError, match=re.escape(f"{name} {runs}: ")):
            getattr(ds, name)[0:4]
    other = 1 - chunk  # the intact chunk still reads
    rows = slice(2 * other, 2 * other + 2)
    assert np.isfinite(ds.labels[rows]).all() and np.isfinite(ds.features[rows]).all()
    if array in ("features", "labels"):
        model = store.parent / "model"
        rc, _, err = run_cli(
            capsys,
            ["train", str(store), "--arch", "dnn", "--epochs", "1", "--quiet", "--out", str(model)],
        )
        assert rc == 2 and f"{array} {runs}" in one_error_line(err)
        assert not model.exists() or not any(model.iterdir())  # no model, no checkpoint

    # dataset info without --verify never prints statistics of damaged labels.
    rc, out, err = run_cli(capsys, ["dataset", "info", str(store)])
    if how == "flip" and array != "labels":
        assert rc == 0  # sizes agree; altered bytes outside the labels need --verify
    else:
        assert rc == 2 and out == "" and f"{array} {runs}" in one_error_line(err)

    # The same generate command regenerates exactly that chunk, to the same bytes.
    rc, _, err = run_cli(capsys, [*ARGV, "--out", str(store)])
    assert rc == 0 and "regenerating 1 damaged chunk" in err and "Traceback" not in err
    assert computed == [chunk]
    assert all_files(store) == all_files(pristine)
    rc, out, _ = run_cli(capsys, ["dataset", "info", str(store), "--verify"])
    assert rc == 0 and "no damage found" in out


def test_several_damaged_chunks_are_all_listed_and_repaired(pristine, store, capsys, computed):
    damage(store, "delete", "labels", 1)
    damage(store, "truncate", "target", 0)
    damage(store, "flip", "vel", 1)
    rc, out, err = run_cli(capsys, ["dataset", "info", str(store), "--verify"])
    assert rc == 2
    lines = out.splitlines()
    assert len(lines) == 3 and all(s.startswith("damaged   ") for s in lines)
    assert {s.split(":")[0].split("   ")[1] for s in lines} == {
        "target chunk 0 (runs 0..1)",
        "labels chunk 1 (runs 2..3)",
        "vel chunk 1 (runs 2..3)",
    }
    assert "(2 of 2 chunks)" in one_error_line(err)
    assert main([*ARGV, "--out", str(store)]) == 0
    assert sorted(computed) == [0, 1]
    assert all_files(store) == all_files(pristine)


def test_generation_is_deterministic(pristine, tmp_path):
    """What repair relies on: the same command, from scratch, gives the same bytes."""
    again = tmp_path / "again"
    assert main([*ARGV, "--out", str(again)]) == 0
    assert all_files(again) == all_files(pristine)


def test_partial_files_are_removed_at_the_next_start(pristine, store, computed):
    leftovers = [
        store / "labels" / "c" / "1" / "0" / "0" / "0.0123abcd.partial",
        store / "integrity" / "c" / "0" / "0" / "0.4567cdef.partial",
        store / "done" / "c" / "1.89abcdef.partial",
    ]
    for f in leftovers:
        f.write_bytes(b"half a file")
    creating = store.parent / f".{store.name}.creating-deadbeef"  # a killed creation's
    (creating / "features").mkdir(parents=True)
    other = store.parent / ".other.creating-0badc0de"  # another store's: not ours
    other.mkdir()
    # Chunk 1 unfinished (its marker gone): its files are cleared and redone.
    (store / "done" / "c" / "1").unlink()
    assert main([*ARGV, "--out", str(store)]) == 0
    assert computed == [1]
    assert not any(f.exists() for f in leftovers)
    assert all_files(store) == all_files(pristine)
    assert not lock_path(store).exists() and not creating.exists() and other.exists()


# ----------------------------------------------------------------------------- old stores


def _strip_records(store: Path) -> None:
    """Turn a store into one written before integrity records existed."""
    shutil.rmtree(store / "integrity")
    meta = json.loads((store / "zarr.json").read_text())
    del meta["attributes"]["integrity"]
    (store / "zarr.json").write_text(json.dumps(meta, indent=2))


def test_store_without_records_is_read_with_a_warning(store, capsys, monkeypatch, computed):
    _strip_records(store)
    legacy = all_files(store)
    monkeypatch.setattr(integrity, "_WARNED", set())
    capsys.readouterr()
    ds = open_dataset(store)
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("neuroflock: warning: ")
    assert "no integrity records" in err and "new --out" in err
    assert np.isfinite(ds.labels[:]).all() and not ds.checksums
    rc, out, _ = run_cli(capsys, ["dataset", "info", str(store), "--verify"])
    assert rc == 0 and "sizes and headers; no checksums" in out and "no checksums" in out

    # Missing and truncated files are still found (sizes against the blosc header).
    damage(store, "delete", "labels", 1)
    damage(store, "truncate", "features", 0)
    ds = open_dataset(store)
    with pytest.raises(FileFormatError, match=r"labels chunk 1 \(runs 2..3\): file .* missing"):
        ds.labels[:]
    with pytest.raises(FileFormatError, match=r"features chunk 0 \(runs 0..1\): .*truncated"):
        ds.features[0:1]
    rc, out, err = run_cli(capsys, ["dataset", "info", str(store), "--verify"])
    assert rc == 2 and len(out.splitlines()) == 2
    assert err.splitlines()[-1].startswith("neuroflock: error: ") and "Traceback" not in err

    # ... and repaired: the same command rewrites them; the store stays record-less.
    assert main([*ARGV, "--out", str(store)]) == 0
    assert sorted(computed) == [0, 1]
    assert all_files(store) == legacy


def test_nan_labels_in_a_done_chunk_are_an_error(store, capsys, monkeypatch):
    import zarr

    _strip_records(store)  # without records, a rewritten chunk looks intact
    monkeypatch.setattr(integrity, "_WARNED", {str(store)})
    labels = zarr.open_group(str(store), mode="r+")["labels"]
    y = labels[2:4]
    y[0, 3, 1] = np.nan
    labels[2:4] = y
    rc, out, err = run_cli(capsys, ["dataset", "info", str(store)])
    assert rc == 2 and out == ""
    line = one_error_line(err)
    assert "labels chunk 1 (runs 2..3): NaN or infinite labels in 1 of 120 samples" in line


# ----------------------------------------------------------------------------- the lock


def test_second_writer_gets_one_line_naming_the_holder(pristine, store, capsys, computed):
    (store / "done" / "c" / "1").unlink()  # work left to do
    before = all_files(store)
    with folder_lock(store, what="generate") as lockfile:
        assert lockfile == store.parent.resolve() / ".data.lock"
        holder = json.loads(lockfile.read_text())
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        rc, out, err = run_cli(capsys, [*ARGV, "--out", str(store)])
        assert rc == 2 and out == ""
        line = one_error_line(err)
        assert f"{store} is locked by another neuroflock generate" in line
        assert (
            f"pid {os.getpid()} on host {socket.gethostname()}, started {holder['started']}" in line
        )
        assert computed == [] and all_files(store) == before
    assert not lockfile.exists()  # released on exit
    assert main([*ARGV, "--out", str(store)]) == 0
    assert computed == [1] and all_files(store) == all_files(pristine)


def test_lock_is_released_when_the_job_fails(tmp_path):
    folder = tmp_path / "out"
    with pytest.raises(RuntimeError), folder_lock(folder, what="generate"):
        raise RuntimeError("boom")
    assert not lock_path(folder).exists()
    with folder_lock(folder, what="generate"):  # free again
        pass


def test_two_names_of_one_folder_share_its_lock(tmp_path):
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real)
    with (
        folder_lock(real, what="generate"),
        pytest.raises(ConfigError, match=f"pid {os.getpid()}"),
        folder_lock(link, what="generate"),
    ):
        pass


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_lock_is_taken_over(tmp_path, capsys):
    folder = tmp_path / "out"
    lockfile = lock_path(folder)
    stale = {
        "pid": _dead_pid(),
        "host": socket.gethostname(),
        "started": "then",
        "what": "generate",
    }
    lockfile.write_text(json.dumps(stale))
    capsys.readouterr()
    with folder_lock(folder, what="generate"):
        assert json.loads(lockfile.read_text())["pid"] == os.getpid()
        with (
            pytest.raises(ConfigError, match=f"pid {os.getpid()}"),
            folder_lock(folder, what="generate"),
        ):
            pass
    err = capsys.readouterr().err
    assert f"took over the stale lock of {folder}" in err and f"pid {stale['pid']}" in err
    assert not lockfile.exists()


def test_lock_of_another_host_is_never_taken_over(tmp_path):
    folder = tmp_path / "out"
    other = {"pid": 1, "host": "elsewhere.example", "started": "then", "what": "generate"}
    lock_path(folder).write_text(json.dumps(other))
    held = r"pid 1 on host elsewhere\.example.*delete .*\.out\.lock"
    with pytest.raises(ConfigError, match=held), folder_lock(folder, what="generate"):
        pass
    assert json.loads(lock_path(folder).read_text()) == other  # left alone


def test_lock_held_by_another_process_then_killed(store, capsys, computed):
    """A real second process holds the lock; once SIGKILLed its lock is stale."""
    (store / "done" / "c" / "0").unlink()
    script = textwrap.dedent(
        f"""
        import sys, time
        from neuroflock.core.locks import folder_lock
        with folder_lock({str(store)!r}, what="generate"):
            print("locked", flush=True)
            time.sleep(600)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        rc, _, err = run_cli(capsys, [*ARGV, "--out", str(store)])
        assert rc == 2 and f"pid {proc.pid} on host" in one_error_line(err)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert lock_path(store).exists()  # a SIGKILL leaves the file, not the flock
    rc, _, err = run_cli(capsys, [*ARGV, "--out", str(store)])
    assert rc == 0 and f"took over the stale lock of {store}" in err
    assert computed == [0] and not lock_path(store).exists()


def test_two_generates_on_one_new_folder(pristine, tmp_path):
    """Started together on a new --out: one writes the store, the other gets one line."""
    out = tmp_path / "shared"
    env = {**os.environ, "NEUROFLOCK_JAX_CACHE": jax.config.jax_compilation_cache_dir}
    cmd = [sys.executable, "-m", "neuroflock.commands.cli", *ARGV, "--out", str(out)]
    procs = [
        subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    assert sorted(rc for rc, _, _ in results) in ([0, 0], [0, 2]), results
    for rc, _, err in results:
        if rc == 2:  # it came while the other held the lock
            assert "is locked by another neuroflock generate (pid " in one_error_line(err)
        else:
            assert "Traceback" not in err
    assert all_files(out) == all_files(pristine)
    assert not list(tmp_path.glob(".shared*"))  # no lock, no .creating-* folder left


# ----------------------------------------------------------------------------- Ray


def test_ray_local_keeps_rays_authentication(monkeypatch):
    """--ray local must not switch Ray's token authentication off (works without Ray)."""
    monkeypatch.delenv("RAY_AUTH_MODE", raising=False)
    fake = types.ModuleType("ray")
    monkeypatch.setitem(sys.modules, "ray", fake)
    assert pool.import_ray() is fake
    assert "RAY_AUTH_MODE" not in os.environ


@pytest.mark.slow  # a Ray cluster's start-up: ~25 s on two cores
def test_ray_local_generates_with_the_default_authentication(pristine, tmp_path):
    """A local cluster under Ray's default authentication (HOME moved: any token it
    makes stays in tmp_path) writes the same store."""
    pytest.importorskip("ray")
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(HOME=str(home), NEUROFLOCK_JAX_CACHE=jax.config.jax_compilation_cache_dir)
    out = tmp_path / "ray"
    cmd = [sys.executable, "-m", "neuroflock.commands.cli", *ARGV, "--ray", "local"]
    started = time.monotonic()
    proc = subprocess.run(
        [*cmd, "--workers", "2", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, (proc.stderr[-2000:], time.monotonic() - started)
    assert all_files(out) == all_files(pristine)
    probe = "from ray._raylet import AuthenticationMode as A, get_authentication_mode as m\n"
    probe += "print(m() == A.TOKEN)"
    mode = subprocess.run(
        [sys.executable, "-c", probe], env=env, capture_output=True, text=True
    ).stdout.strip()
    if mode == "True":  # this Ray authenticates by default: the token was made and used
        assert (home / ".ray" / "auth_token").is_file()
