"""A large flock end to end, as a user runs it: ``neuroflock simulate`` against the step.

Usage: python benchmarks/cli_sizes.py [--sizes 10000 100000] [--record every=1 final]
       [--repeats 3] [--threads 1] [--model basic-dnn]

For each size n and each recording (``every=K`` keeps every K-th time step,
``final`` only the initial and final states) it runs the command a user types,

    neuroflock simulate basic --controller dnc --model MODEL --agents n --runs 1
        --seed 8080 --time T --out TMP --quiet --set record.every=K

for a short and a long run (10 and 210 control steps) and prints the difference of
their wall times over the 200 control steps between them: the cost per control step
of everything the command does (the loop, progress, metrics, the trajectory file),
with its start, imports and compile cancelled out. Beside it, in a process of its
own, the DNC's control step alone as ``benchmarks/sizes.py`` times it (jitted,
``block_until_ready``), and the ratio of the two. Medians over ``--repeats``.

``--threads N`` pins XLA to N threads in both (the flag is read when JAX starts, so
it goes into the environment of every process); 0 leaves XLA on every core.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHORT, LONG = 10, 210
"""Control steps of the two runs (3 and 63 time units at eta * dt = 0.3)."""


def _env(threads: int) -> dict[str, str]:
    env = dict(os.environ)
    if threads:
        env["XLA_FLAGS"] = (
            env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
            f"intra_op_parallelism_threads={threads}"
        ).strip()
    return env


def cli_seconds(n: int, steps: int, record: str, model: str, env: dict[str, str]) -> float:
    """Wall seconds of one ``neuroflock simulate`` of ``steps`` control steps."""
    rec = ["--set", "record.final_only=true"] if record == "final" else []
    if record.startswith("every="):
        rec = ["--set", f"record.{record}"]
    with tempfile.TemporaryDirectory(prefix="nf-cli-") as tmp:
        cmd = [
            sys.executable, "-m", "neuroflock.commands.cli", "simulate", "basic",
            "--controller", "dnc", "--model", model, "--agents", str(n), "--runs", "1",
            "--seed", "8080", "--time", f"{0.3 * steps:g}", "--out", f"{tmp}/out",
            "--quiet", *rec,
        ]  # fmt: skip
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, check=True)
        sec = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in Path(tmp, "out").iterdir())
    print(f"    {steps:4d} control steps: {sec:7.2f} s, wrote {size / 1e6:8.1f} MB", flush=True)
    return sec


def dnc_step_ms(n: int, model: str, repeats: int, env: dict[str, str]) -> float:
    """Median ms of the DNC's step alone (benchmarks/sizes.py's timing), own process."""
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import jax, sizes;"
        "s, c = sizes.controllers(int(sys.argv[2]), sys.argv[3]); ctrl, p, k = c['dnc'];"
        "print(sizes._timings(jax.jit(ctrl.step), (p, s, k), int(sys.argv[4]))[0])"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(HERE), str(n), model, str(repeats)],
        env=env,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    return 1e3 * float(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--record", nargs="*", default=["every=1", "final"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="pin XLA to N threads (0: all)")
    ap.add_argument("--model", default="basic-dnn", help="model folder or shipped name")
    args = ap.parse_args()
    env = _env(args.threads)
    pinned = f"XLA pinned to {args.threads} thread(s)" if args.threads else "XLA on all cores"
    print(f"{os.cpu_count()} CPUs, {pinned}; dnc: {args.model}", flush=True)
    for n in args.sizes:
        calls = 20 if n <= 10_000 else 7
        # Timed before and after the commands, so both see the same machine.
        alone = [dnc_step_ms(n, args.model, calls, env)]
        results = []
        for record in args.record:
            per = []
            for _ in range(args.repeats):
                short = cli_seconds(n, SHORT, record, args.model, env)
                long = cli_seconds(n, LONG, record, args.model, env)
                per.append(1e3 * (long - short) / (LONG - SHORT))
            results.append((record, statistics.median(per)))
        alone.append(dnc_step_ms(n, args.model, calls, env))
        step = statistics.mean(alone)
        print(
            f"{n:7d} agents: DNC step alone {alone[0]:.2f} ms before, {alone[1]:.2f} ms after"
            f" (medians of {calls} calls)",
            flush=True,
        )
        for record, ms in results:
            print(
                f"{n:7d} agents, record {record:8s}: simulate {ms:8.2f} ms per control step"
                f" (median of {args.repeats}), {ms / step:5.2f} x the DNC step",
                flush=True,
            )


if __name__ == "__main__":
    main()
