"""``reproduce --ray``: stages as Ray tasks on a local multi-node cluster.

The cluster (``ray.cluster_utils.Cluster``: a head with no CPUs and two 1-CPU nodes, so
every task runs on a worker node) is started and stopped here, with HOME in a temporary
folder (Ray's default token authentication writes its token there) and this checkout's
``src`` and ``tests`` on the nodes' PYTHONPATH (the stage work of
``tests/cluster_jobs.py``). Without Ray the cluster tests skip, except under CI=true.
"""

from __future__ import annotations

import functools
import json
import os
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
from neuroflock.workflows import cluster as cl
from neuroflock.workflows.reproduce import StageJob, Stages, stage_done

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
        "import neuroflock.workflows.plan, neuroflock.workflows.cluster\n"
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
    saved = {k: os.environ.get(k) for k in ("HOME", "PYTHONPATH", "RAY_AUTH_MODE")}
    os.environ["HOME"] = str(home)  # Ray's token goes here, not into the real HOME
    os.environ.pop("RAY_AUTH_MODE", None)  # Ray's default authentication
    paths = [str(Path(neuroflock.__file__).parents[1]), str(TESTS)]
    os.environ["PYTHONPATH"] = os.pathsep.join([*paths, saved["PYTHONPATH"] or ""]).rstrip(
        os.pathsep
    )
    ray = require("ray")
    from ray.cluster_utils import Cluster

    if ray.is_initialized():
        ray.shutdown()
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 0, "include_dashboard": False})
    try:
        for _ in range(2):
            c.add_node(num_cpus=1)
        c.wait_for_nodes()
        yield c
    finally:
        if ray.is_initialized():
            ray.shutdown()
        c.shutdown()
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


def test_unreachable_address_is_one_line_error(tmp_path):
    require("ray")
    env = dict(os.environ, RAY_gcs_rpc_server_reconnect_timeout_s="5")
    code = (
        "import sys\nfrom neuroflock.commands.cli import main\n"
        f"sys.exit(main(['reproduce', '--only', 'basic', '--ray', '127.0.0.1:9', "
        f"'--out', {str(tmp_path / 'r')!r}]))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("neuroflock:")]
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert lines and "cannot start or reach Ray at '127.0.0.1:9'" in lines[-1]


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


def test_a_lost_node_costs_only_its_task(cluster, tmp_path):
    """A node killed while it runs a stage: Ray runs the task again on the other node,
    which keeps the steps the first one finished; the finished stage is not redone."""
    done_first = _job(tmp_path, "first", 0.1)
    long = _job(tmp_path, "long", 2.0, count=4)
    with cl.RayExecutor(cluster.address, tmp_path, say=lambda m: None) as ex:
        ex.run([done_first])
        errors: list[BaseException] = []

        def run() -> None:
            try:
                ex.run([long])
            except BaseException as exc:  # re-raised below
                errors.append(exc)

        thread = threading.Thread(target=run)
        thread.start()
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


def _claims(report: Path) -> dict:
    """What a report claims and measures, without wall times and step times."""
    doc = json.loads((report / "eval" / "basic" / "evaluation.json").read_text())
    rows = {
        label: {k: v for k, v in row.items() if "ms" not in k and "seconds" not in k}
        for label, row in doc["rows"].items()
    }
    return rows


@pytest.mark.slow  # the quick profile's basic stages twice: ~15 min on two cores
def test_quick_basic_on_ray_matches_the_local_run(cluster, tmp_path):
    from neuroflock.workflows.plan import build_plan
    from neuroflock.workflows.reproduce import reproduce

    local = reproduce("quick", tmp_path / "local", only=("basic",), log=lambda m: None)
    memory = {s.name: s.memory for s in build_plan("quick", only=("basic",)).stages}
    with cl.RayExecutor(cluster.address, tmp_path / "ray", memory=memory) as ex:
        on_ray = reproduce("quick", tmp_path / "ray", only=("basic",), executor=ex)
    assert on_ray.exists() and local.exists()
    # Deterministic stages: bit-identical files.
    for rel in (
        "data/basic/store",
        "models/chain-basic-dnn/model/weights.safetensors",
    ):
        a, b = tmp_path / "local" / rel, tmp_path / "ray" / rel
        files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file()) if a.is_dir() else []
        for f in files or [Path()]:
            assert (a / f).read_bytes() == (b / f).read_bytes(), rel
    assert _claims(tmp_path / "local") == _claims(tmp_path / "ray")
    local_page, ray_page = local.read_text(), on_ray.read_text()
    assert local_page.count("PASS") == ray_page.count("PASS")
    assert local_page.count("FAIL") == ray_page.count("FAIL")
