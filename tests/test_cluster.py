"""``reproduce --ray``: stages as Ray tasks on a local multi-node cluster.

The cluster (``ray.cluster_utils.Cluster``: a head with no CPUs and two 1-CPU nodes, so
every task runs on a worker node) is started and stopped here, with HOME in a temporary
folder (Ray's default token authentication writes its token there) and this checkout's
``src`` and ``tests`` on the nodes' PYTHONPATH (the stage work of
``tests/cluster_jobs.py``). Without Ray the cluster tests skip, except under CI=true.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest

import neuroflock
from conftest import require
from neuroflock.commands.cli import main
from neuroflock.core.errors import NeuroflockError
from neuroflock.workflows.reproduce import cluster as cl
from neuroflock.workflows.reproduce.stages import StageJob, Stages, stage_done

TESTS = Path(__file__).parent
sys.path.insert(0, str(TESTS))
import cluster_jobs  # noqa: E402


def _wait_for(check, seconds=120.0, what="condition"):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if check():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


# --------------------------------------------------------------------- without Ray


def test_ray_missing_is_one_line_error(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    rc = main(["reproduce", "--only", "basic", "--ray", "local", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0
    assert "--ray needs Ray" in err and "neuroflock[cluster]" in err


def test_a_local_run_imports_no_ray():
    code = (
        "import sys\n"
        "import neuroflock.commands.cli, neuroflock.workflows.reproduce\n"
        "import neuroflock.workflows.reproduce.plan, neuroflock.workflows.reproduce.cluster\n"
        "assert 'ray' not in sys.modules, 'ray imported'\n"
    )
    env = dict(os.environ, PYTHONPATH=str(Path(neuroflock.__file__).parents[1]))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]


class _FakeRay:
    """Enough of Ray for the shared-disk probe: tasks run here, in ``folder_of``."""

    class exceptions:  # noqa: N801 - Ray's module name
        class GetTimeoutError(Exception):
            pass

    def __init__(self, folder_of):
        self.folder_of = folder_of

    def remote(self, **_):
        fake = self

        class Task:
            def options(self, **_):
                return self

            def remote(self, folder, token):
                return cl._probe_task(str(fake.folder_of(folder)), token)

        return lambda fn: Task()

    def get(self, refs, timeout=None):
        return refs


def _probe(tmp_path, monkeypatch, folder_of):
    strategies = types.ModuleType("ray.util.scheduling_strategies")
    strategies.NodeAffinitySchedulingStrategy = lambda node, soft: None
    monkeypatch.setitem(sys.modules, "ray.util.scheduling_strategies", strategies)
    ex = cl.RayExecutor("auto", tmp_path / "report")
    ex._ray = _FakeRay(folder_of)
    ex.check_shared_disk([{"NodeID": "n1", "NodeManagerAddress": "10.0.0.7"}])


def test_shared_disk_probe_passes_on_one_disk(tmp_path, monkeypatch):
    _probe(tmp_path, monkeypatch, lambda folder: folder)
    assert not (tmp_path / "report" / cl.PROBE_DIR).exists()  # cleaned up


def test_a_node_without_the_shared_disk_is_one_clear_error(tmp_path, monkeypatch):
    # The node's "same path" is another folder: it sees none of the driver's files.
    elsewhere = tmp_path / "node-disk"
    elsewhere.mkdir()
    with pytest.raises(NeuroflockError, match="not on a disk every Ray node shares") as err:
        _probe(tmp_path, monkeypatch, lambda folder: elsewhere)
    assert "10.0.0.7" in str(err.value) and "\n" not in str(err.value)


def test_task_options_declare_cpu_memory_retries():
    ex = cl.RayExecutor("auto", Path("/r"), memory={"models/m": 3 * 2**30, "eval/e": 2**20})
    ex._node_memory = 2 * 2**30
    job = StageJob(Path("/r/models/m"), {}, print)
    opts = ex.options(job)
    assert opts["num_cpus"] == 1 and opts["max_retries"] == cl.RETRIES
    assert opts["retry_exceptions"] is False
    assert opts["memory"] == 2 * 2**30  # capped at the largest node's
    assert opts["runtime_env"]["env_vars"]["XLA_FLAGS"] == cl.TASK_ENV["XLA_FLAGS"]
    assert ex.options(StageJob(Path("/r/eval/e"), {}, print))["memory"] == 2**20
    assert "memory" not in ex.options(StageJob(Path("/r/eval/x"), {}, print))


# --------------------------------------------------------------------- on a cluster


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head (0 CPUs) and two 1-CPU nodes; yields the Cluster, connected."""
    home = tmp_path_factory.mktemp("home")
    names = ("HOME", "PYTHONPATH", "RAY_AUTH_MODE", "RAY_memory_usage_threshold")
    saved = {k: os.environ.get(k) for k in names}
    os.environ["HOME"] = str(home)  # Ray's token goes here, not into the real HOME
    os.environ.pop("RAY_AUTH_MODE", None)  # Ray's default authentication
    # Ray's memory monitor kills the newest task when the host's memory passes 95%; this
    # host is shared with jobs Ray does not know of (a training took 8 GB of 24 here), so
    # the nodes only kill at 99%.
    os.environ["RAY_memory_usage_threshold"] = "0.99"  # noqa: SIM112 - Ray's own name
    paths = [str(Path(neuroflock.__file__).parents[1]), str(TESTS)]
    os.environ["PYTHONPATH"] = os.pathsep.join([*paths, saved["PYTHONPATH"] or ""]).rstrip(
        os.pathsep
    )
    ray = require("ray")
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    # The Cluster records its address where a plain ray.init() on this host looks for
    # one to join (/tmp/ray/ray_current_cluster): put back what was there, so that
    # other jobs' local Ray instances (generate --ray local) do not join this one.
    from ray._private.utils import get_ray_address_file

    address_file = Path(get_ray_address_file(None))
    before = address_file.read_bytes() if address_file.exists() else None

    def restore_address_file() -> None:
        if before is None:
            address_file.unlink(missing_ok=True)
        else:
            address_file.write_bytes(before)

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    restore_address_file()
    try:
        for _ in range(2):
            c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()
        restore_address_file()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _job(root: Path, name: str, seconds: float, count: int = 1) -> StageJob:
    work = functools.partial(cluster_jobs.steps, seconds=seconds, count=count)
    return StageJob(root / "s" / name, {"stage": name, "seconds": seconds}, work)


def _attempts(job: StageJob) -> list[str]:
    return (job.folder / "attempts").read_text().split("\n")[:-1]


def test_stages_run_as_tasks_on_both_nodes_and_rerun_skips(cluster, tmp_path):
    jobs = [_job(tmp_path, "a", 1.5), _job(tmp_path, "b", 1.5)]
    said: list[str] = []
    with cl.RayExecutor(cluster.address, tmp_path, say=said.append) as ex:
        assert "2 node(s) with CPUs, 2 CPUs" in said[0]
        Stages(2, said.append, ex).run_all(jobs, 1)
        # The two stages ran side by side, one per 1-CPU node, and recorded as done.
        nodes = {_attempts(j)[0].split()[0] for j in jobs}
        assert len(nodes) == 2
        assert all(stage_done(j.folder, j.spec) for j in jobs)
        assert any(m.startswith("[2/2] s/") and "done in" in m for m in said)
        said.clear()
        Stages(2, said.append, ex).run_all(jobs, 1)  # the same command again
    assert [len(_attempts(j)) for j in jobs] == [1, 1]  # nothing redone
    assert sum("skipped" in m for m in said) == 2
    assert not any("on Ray" in m for m in said)  # no task at all


@pytest.mark.slow  # 30-75 s on 2 cores; two other cluster tests keep Ray in the default run
def test_local_starts_its_own_instance_beside_a_running_cluster(cluster, tmp_path):
    said: list[str] = []
    job = _job(tmp_path, "here", 0.1)
    with cl.RayExecutor("local", tmp_path, cpus=1, say=said.append) as ex:
        ex.run([job])
    # One node of one CPU: not the test's cluster (three nodes), which ray.init()
    # without an address would have joined.
    assert "1 node(s) with CPUs, 1 CPUs" in said[0]
    assert stage_done(job.folder, job.spec)


def test_a_stages_own_error_is_raised_not_retried(cluster, tmp_path):
    ok = _job(tmp_path, "ok", 0.1)
    bad = StageJob(tmp_path / "s" / "bad", {"stage": "bad"}, cluster_jobs.fails)
    with (
        cl.RayExecutor(cluster.address, tmp_path, say=lambda m: None) as ex,
        pytest.raises(ValueError, match="this stage fails"),
    ):
        ex.run([bad, ok])
    assert len(_attempts(bad)) == 1 and not stage_done(bad.folder, bad.spec)
    assert stage_done(ok.folder, ok.spec)  # the other stage ran to its end


@pytest.mark.slow  # 30-75 s on 2 cores; two other cluster tests keep Ray in the default run
def test_driver_killed_and_rerun_skips_finished_stages(cluster, tmp_path):
    def drive(seconds: float) -> subprocess.Popen:
        cmd = [sys.executable, str(TESTS / "cluster_jobs.py"), cluster.address, str(tmp_path)]
        return subprocess.Popen(
            [*cmd, str(seconds)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )

    a, b = tmp_path / "s" / "a", tmp_path / "s" / "b"
    first = drive(600.0)
    try:
        _wait_for(lambda: (a / "stage.json").exists() and (b / "running").exists(), 180, "a, b")
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    assert not (b / "stage.json").exists()
    second = drive(0.1)
    out, _ = second.communicate(timeout=300)
    assert second.returncode == 0, out[-2000:]
    assert "[1/2] s/a: skipped" in out and "s/b: done" in out
    assert len((a / "attempts").read_text().splitlines()) == 1  # a not redone
    assert len((b / "attempts").read_text().splitlines()) == 2  # b restarted
    assert (b / "stage.json").exists()


def _run_in_thread(
    ex: cl.RayExecutor, job: StageJob
) -> tuple[threading.Thread, list[BaseException]]:
    """``ex.run([job])`` in a started thread; what it raises lands in the list."""
    errors: list[BaseException] = []

    def run() -> None:
        try:
            ex.run([job])
        except BaseException as exc:  # re-raised by the test
            errors.append(exc)

    thread = threading.Thread(target=run)
    thread.start()
    return thread, errors


@pytest.mark.slow  # 30-75 s on 2 cores; two other cluster tests keep Ray in the default run
def test_a_lost_node_costs_only_its_task(cluster, tmp_path):
    """A node killed while it runs a stage: Ray runs the task again on the other node,
    which keeps the steps the first one finished; the finished stage is not redone."""
    done_first = _job(tmp_path, "first", 0.1)
    long = _job(tmp_path, "long", 2.0, count=4)
    with cl.RayExecutor(cluster.address, tmp_path, say=lambda m: None) as ex:
        ex.run([done_first])
        thread, errors = _run_in_thread(ex, long)
        _wait_for(lambda: (long.folder / "step-0").exists(), 120, "the first step")
        victim = (long.folder / "running").read_text()
        (node,) = [n for n in cluster.list_all_nodes() if n.node_id == victim]
        cluster.remove_node(node, allow_graceful=False)
        thread.join(timeout=300)
        assert not thread.is_alive() and not errors, errors
    try:
        attempts = _attempts(long)
        assert len(attempts) == 2 and attempts[1].split()[0] != victim
        # step-0 came from the lost node and was kept; the others from the survivor.
        assert (long.folder / "step-0").read_text() == victim
        assert all((long.folder / f"step-{i}").read_text() != victim for i in (2, 3))
        assert stage_done(long.folder, long.spec)
        assert len(_attempts(done_first)) == 1
    finally:
        cluster.add_node(num_cpus=1)  # two nodes again for any later test
        cluster.wait_for_nodes()


# --------------------------------------------------------------------- the chain

_CLAIM = re.compile(r'<li class="claim"><span class="\w+">(PASS|FAIL)</span> (.*?)</li>')


def _metrics(rows: dict | list) -> object:
    """Evaluation rows without their timings (wall-clock, not deterministic)."""
    if isinstance(rows, dict):
        return {k: _metrics(v) for k, v in rows.items() if "ms" not in k and "seconds" not in k}
    if isinstance(rows, list):
        return [_metrics(v) for v in rows]
    return rows


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _compare_runs(local: Path, ray: Path) -> dict[str, object]:
    """Where two reports of the same command agree: {what: True or what differs}."""
    out: dict[str, object] = {}
    for rel in ("data/basic/store", "models/chain-basic-dnn/model"):
        a, b = _files(local / rel), _files(ray / rel)
        # Not checkpoint.safetensors: it records the fit's elapsed wall time (the budget).
        keep = [
            k
            for k in a
            if (k.endswith((".safetensors", ".npz")) and not k.endswith("checkpoint.safetensors"))
            or "/c/" in k
            or k == "zarr.json"
        ]
        out[rel] = [
            k for k in sorted(set(a) | set(b)) if k in keep and a.get(k) != b.get(k)
        ] or True
    evals = ["eval/basic/evaluation.json", "eval/chain/evaluation.json"]
    # The size sweep where the profile has one (the quick profile leaves it to paper's).
    from neuroflock.workflows.reproduce.profiles import PROFILES

    evals += ["eval/sizes/sizes.json"] if PROFILES["quick"].sizes else []
    for rel in evals:
        key = "rows"
        a = _metrics(json.loads((local / rel).read_text())[key])
        b = _metrics(json.loads((ray / rel).read_text())[key])
        out[rel] = True if a == b else {"local": a, "ray": b}
    for name in sorted(p.name for p in (local / "eval" / "robustness").glob("*.json")):
        a = _metrics(json.loads((local / "eval" / "robustness" / name).read_text()))
        b = _metrics(json.loads((ray / "eval" / "robustness" / name).read_text()))
        out[f"eval/robustness/{name}"] = a == b or {"local": a, "ray": b}
    ca = _CLAIM.findall((local / "index.html").read_text())
    cb = _CLAIM.findall((ray / "index.html").read_text())
    out["claims"] = ca == cb or {"local": ca, "ray": cb}
    return out


@pytest.mark.slow  # the quick profile's basic stages twice: ~15-20 min on two busy cores
def test_quick_basic_on_ray_matches_the_local_run(cluster, tmp_path):
    """``reproduce --profile quick --only basic`` locally (one process) and with
    ``--ray ADDRESS`` on the two-node cluster: the same data, model, metrics and claims.
    Step times and wall times differ (they are measured) and are left out."""
    env = dict(os.environ)
    base = [sys.executable, "-m", "neuroflock.commands.cli", "reproduce", "--profile", "quick"]
    base += ["--only", "basic"]
    runs = {}
    for name, extra in (("local", []), ("ray", ["--ray", cluster.address])):
        t0 = time.monotonic()
        proc = subprocess.run(
            [*base, *extra, "--out", str(tmp_path / name)],
            env=env,
            capture_output=True,
            text=True,
            timeout=3600,
        )
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs[name] = time.monotonic() - t0
    result = _compare_runs(tmp_path / "local", tmp_path / "ray")
    print(json.dumps({"seconds": runs, "same": result}, indent=1, default=str)[:20000])
    assert all(v is True for v in result.values()), [k for k, v in result.items() if v is not True]


@pytest.mark.slow  # a small model trained twice on the cluster: a few minutes
def test_a_node_killed_while_training_gives_the_undisturbed_model(cluster, tmp_path):
    """A worker node killed while it trains (after its first DAgger round was kept):
    the task runs again on a new node, resumes from the kept round, and the model
    equals the one trained undisturbed; the finished stage is not redone."""
    from neuroflock.workflows.reproduce import profiles, work

    quick = profiles.PROFILES["quick"]
    tiny = dataclasses.replace(
        quick, data_runs=4, data_time=20.0, dnn_epochs=5, dnn_dagger_rounds=3,
        dnn_dagger_epochs=3, dagger_runs=2, chunk_runs=2,
    )  # fmt: skip
    data_cfg = dataclasses.replace(
        profiles.eval_config("basic", tiny), runs=tiny.data_runs, time=tiny.data_time
    )
    _, (job,) = work.data_and_models(
        tmp_path, "basic", data_cfg, [("m", "dnn", 0)], tiny, 1, lambda m: None
    )
    calm = dataclasses.replace(job, folder=tmp_path / "models" / "calm")
    hit = dataclasses.replace(job, folder=tmp_path / "models" / "hit")
    with cl.RayExecutor(cluster.address, tmp_path, say=lambda m: None) as ex:
        ex.run([calm])
        calm_marker = (calm.folder / "stage.json").read_bytes()
        thread, errors = _run_in_thread(ex, hit)
        kept = hit.folder / "model" / "dagger" / "round-001" / "model" / "model.json"
        _wait_for(kept.exists, 600, "the first kept DAgger round")
        kept_bytes = kept.read_bytes()
        assert not (hit.folder / "stage.json").exists(), "trained before the kill"
        for node in list(cluster.worker_nodes):
            cluster.remove_node(node, allow_graceful=False)
        cluster.add_node(num_cpus=1)
        thread.join(timeout=900)
        assert not thread.is_alive() and not errors, errors
    try:
        weights = "model/weights.safetensors"
        assert (hit.folder / weights).read_bytes() == (calm.folder / weights).read_bytes()
        assert kept.read_bytes() == kept_bytes  # the kept round was not trained again
        assert (calm.folder / "stage.json").read_bytes() == calm_marker  # not redone
    finally:
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
