"""Jobs side by side in spawned processes (workflows.pool) and the reproduce stages
that use them: results in job order, one XLA thread per worker, prefixed output,
a job's error raised, done stages skipped without a process, the wall-time record."""

from __future__ import annotations

import functools
import json
import os
import sys

import pytest

from neuroflock.workflows.pool import MALLOC_ENV, SINGLE_THREAD_XLA, _Prefixed, run_jobs
from neuroflock.workflows.reproduce.stages import StageJob, Stages, WallClock, stage_done


def _env_and_pid(tag: str) -> tuple[str, str | None, int, dict[str, str | None]]:
    print(f"hello from {tag}")
    malloc = {k: os.environ.get(k) for k in MALLOC_ENV}
    return tag, os.environ.get("XLA_FLAGS"), os.getpid(), malloc


def _fail(msg: str) -> None:
    raise RuntimeError(msg)


def _touch(folder, *, text: str) -> None:
    (folder / "out.txt").write_text(text)


def test_two_workers_keep_order_and_run_single_threaded_elsewhere():
    jobs = [(f"job{i}", functools.partial(_env_and_pid, f"t{i}")) for i in range(3)]
    before = os.environ.get("XLA_FLAGS")
    malloc_before = {k: os.environ.get(k) for k in MALLOC_ENV}
    seen = []
    out = run_jobs(jobs, 2, on_done=lambda name, r: seen.append(name))
    assert [r[0] for r in out] == ["t0", "t1", "t2"]
    assert all(r[1] == SINGLE_THREAD_XLA for r in out)
    assert all(r[3] == MALLOC_ENV for r in out)  # glibc keeps freed memory in workers
    assert all(r[2] != os.getpid() for r in out)
    assert sorted(seen) == ["job0", "job1", "job2"]
    assert os.environ.get("XLA_FLAGS") == before  # this process's setting is restored
    assert {k: os.environ.get(k) for k in MALLOC_ENV} == malloc_before
    # One worker: here, in order, this process's environment.
    here = run_jobs(jobs[:2], 1)
    assert [r[2] for r in here] == [os.getpid()] * 2


def test_a_jobs_error_is_raised():
    jobs = [("ok", functools.partial(_env_and_pid, "a")), ("bad", functools.partial(_fail, "boom"))]
    with pytest.raises(RuntimeError, match="boom"):
        run_jobs(jobs, 2)
    with pytest.raises(ValueError, match="at least 1"):
        run_jobs(jobs, 0)


def test_prefixed_stream_marks_every_line_and_redraw():
    class Sink:
        def __init__(self):
            self.text = ""

        def write(self, s):
            self.text += s

        def flush(self):
            pass

    sink = Sink()
    p = _Prefixed(sink, "[m] ")  # type: ignore[arg-type]
    p.write("one\ntw")
    p.write("o\r 50%\r100%\n")
    assert sink.text == "[m] one\n[m] two\r[m]  50%\r[m] 100%\n"


def test_run_all_skips_done_stages_and_runs_the_rest_in_workers(tmp_path):
    said = []
    stages = Stages(3, said.append)
    jobs = [
        StageJob(tmp_path / "a" / f"s{i}", {"i": i}, functools.partial(_touch, text=str(i)))
        for i in range(3)
    ]
    jobs[0]()  # done before: skipped without a process
    stages.run_all(jobs, 2)
    assert [(tmp_path / "a" / f"s{i}" / "out.txt").read_text() for i in range(3)] == ["0", "1", "2"]
    assert any("a/s0: skipped" in m for m in said)
    assert sum(": done in" in m for m in said) == 2 and any("2 at a time" in m for m in said)
    assert all(stage_done(j.folder, j.spec) for j in jobs)
    assert not stage_done(jobs[0].folder, {"i": 9})


def test_wall_clock_keeps_every_invocation(tmp_path):
    path = tmp_path / "wall.json"
    first = WallClock(path, workers=2)
    first.start()
    first.stop()
    second = WallClock(path, workers=1)
    second.started = first.started + "-2"  # two invocations within the same second
    second.write()
    entries = json.loads(path.read_text())["invocations"]
    assert [e["finished"] for e in entries] == [True, False]
    assert [e["workers"] for e in entries] == [2, 1]
    assert "of all 2 invocations" in second.summary()
    path.write_text("not json")
    assert WallClock(path, 1).earlier() == []


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))
