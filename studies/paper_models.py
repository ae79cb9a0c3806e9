"""Train chosen models of the paper profile into a reproduce folder, one at a time.

The stages are exactly those of ``neuroflock reproduce --profile paper`` (same specs,
same folders), so a later ``reproduce --profile paper --out ROOT`` reuses every model
this script finished. Use it to spread the profile's training over several processes
(one XLA thread each) or sessions:

    python studies/paper_models.py --out runs/report-paper collision-dnn-s0 predator-dnn
    python studies/paper_models.py --out runs/report-paper basic3d-dnn

Names: SCENARIO-ARCH[-sSEED] as ``reproduce.model_names`` gives them (``-sK`` for the
seeded scenarios basic and collision), and ``basic3d-dnn`` for Section V.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from neuroflock.workflows.reproduce import profiles, work


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="+", help="model names, e.g. collision-dnn-s0")
    ap.add_argument("--out", required=True, help="the reproduce folder")
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--workers", type=int, default=1)
    args = ap.parse_args()
    profile = profiles.PROFILES[args.profile]
    root = Path(args.out)

    def say(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    for name in args.names:
        t0 = time.perf_counter()
        if name == "basic3d-dnn":
            base = profiles.paper_config(profile.fig5_config)
            data_cfg = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
            _, jobs = work.data_and_models(
                root, "basic3d", data_cfg, [(name, "dnn", 0)], profile, args.workers, say
            )
        else:
            scen = name.split("-")[0]
            known = {n: (n, a, s) for n, a, s in profiles.model_names(profile, scen)}
            if name not in known:
                sys.exit(f"unknown model {name!r} (known for {scen}: {', '.join(known)})")
            data_cfg = dataclasses.replace(
                profiles.eval_config(scen, profile),
                runs=profile.data_runs,
                time=profile.data_time,
            )
            _, jobs = work.data_and_models(
                root, scen, data_cfg, [known[name]], profile, args.workers, say
            )
        for job in jobs:
            job()
        say(f"{name}: {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
