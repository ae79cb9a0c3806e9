"""Wall time of ``neuroflock reproduce`` run three ways on this machine (issue #30).

Usage: python benchmarks/reproduce_wall.py OUT [--profile quick] [--only basic] [--ways w1,w2,ray]

Ways: ``w1`` one local worker process, ``w2`` two, ``ray`` a local Ray cluster of two
one-CPU nodes (``ray.cluster_utils.Cluster``: a head with no CPUs, two nodes of one CPU,
on this machine) that ``reproduce --ray ADDRESS`` runs its stages on. Each way writes
its own report folder ``OUT/WAY`` from scratch (a folder that exists is refused: a rerun
would skip its stages) and the script prints one line per way, then the ratios to
``w1``. Nothing else should run on the machine meanwhile. Needs ``neuroflock[cluster]``
for ``ray``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path


def _reproduce(out: Path, profile: str, only: str, extra: list[str], env: dict[str, str]) -> float:
    # The console script beside this interpreter (the package has no __main__).
    exe = str(Path(sys.executable).with_name("neuroflock"))
    cmd = [exe, "reproduce", "--profile", profile, "--out", str(out)]
    if only:
        cmd += ["--only", only]
    t = time.perf_counter()
    proc = subprocess.run([*cmd, *extra], env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise SystemExit(f"{out.name}: reproduce failed (status {proc.returncode}): {tail}")
    return seconds


def _on_ray(out: Path, profile: str, only: str) -> float:
    import ray
    from ray.cluster_utils import Cluster

    home = out.parent / f".{out.name}-home"
    home.mkdir(parents=True, exist_ok=True)
    # Ray's token goes under this HOME (driver and nodes alike), not the user's.
    env = {**os.environ, "HOME": str(home)}
    os.environ["HOME"] = str(home)
    head = {"num_cpus": 0, "include_dashboard": False}
    cluster = Cluster(initialize_head=True, head_node_args=head)
    try:
        for _ in range(2):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        return _reproduce(out, profile, only, ["--ray", cluster.address], env)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        cluster.shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="folder for the three report folders")
    ap.add_argument("--profile", default="quick")
    ap.add_argument("--only", default="", help="reproduce --only KEYS (default: everything)")
    ap.add_argument("--ways", default="w1,w2,ray")
    args = ap.parse_args()
    ways = [w.strip() for w in args.ways.split(",") if w.strip()]
    unknown = set(ways) - {"w1", "w2", "ray"}
    if unknown:
        ap.error(f"unknown ways {sorted(unknown)} (known: w1, w2, ray)")
    for way in ways:
        if (args.out / way).exists():
            ap.error(f"{args.out / way} exists: its stages would be skipped; choose another OUT")
    args.out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}
    for way in ways:
        out = args.out / way
        if way == "ray":
            seconds[way] = _on_ray(out, args.profile, args.only)
        else:
            workers = ["--workers", way[1:]]
            seconds[way] = _reproduce(out, args.profile, args.only, workers, dict(os.environ))
        print(f"{way}: {seconds[way] / 60:.2f} min ({seconds[way]:.0f} s)", flush=True)
    if "w1" in seconds:
        for way in ways:
            print(f"{way} / w1: {seconds[way] / seconds['w1']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
