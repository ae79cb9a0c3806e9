"""Stage work for the Ray tests (tests/test_cluster.py): importable by Ray's worker
processes, which get this folder on their PYTHONPATH from the test's cluster."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def node_id() -> str:
    """The Ray node this runs on (``local`` outside Ray)."""
    try:
        import ray

        return ray.get_runtime_context().get_node_id()
    except Exception:
        return "local"


def steps(folder: Path, *, seconds: float, count: int = 1) -> None:
    """A stage that resumes: record the attempt, then write ``step-I`` files, one every
    ``seconds``, skipping those an earlier attempt wrote (as a model's checkpoints)."""
    folder = Path(folder)
    with open(folder / "attempts", "a") as f:
        f.write(f"{node_id()} {os.getpid()}\n")
    for i in range(count):
        step = folder / f"step-{i}"
        if step.exists():
            continue
        (folder / "running").write_text(node_id())
        time.sleep(seconds)
        step.write_text(node_id())


def fails(folder: Path) -> None:
    """A stage whose own code fails (not retried)."""
    with open(Path(folder) / "attempts", "a") as f:
        f.write(f"{node_id()}\n")
    raise ValueError("this stage fails")


def drive(address: str, root: str, seconds: float) -> None:
    """A driver: stages ``a`` (quick) and ``b`` (``seconds``) on the cluster."""
    import functools

    from neuroflock.workflows.reproduce.cluster import RayExecutor
    from neuroflock.workflows.reproduce.stages import StageJob, Stages

    base = Path(root)
    jobs = [
        StageJob(base / "s" / "a", {"stage": "a"}, functools.partial(steps, seconds=0.1)),
        StageJob(base / "s" / "b", {"stage": "b"}, functools.partial(steps, seconds=seconds)),
    ]
    say = lambda m: print(m, flush=True)  # noqa: E731
    with RayExecutor(address, base, say=say) as executor:
        Stages(2, say, executor).run_all(jobs, 1)


if __name__ == "__main__":
    drive(sys.argv[1], sys.argv[2], float(sys.argv[3]))
