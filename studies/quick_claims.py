"""The quick profile's evaluations that the paper's claims read, and its report: no size
sweep, robustness sweeps or chain check (they make no claim), so it runs in about a
third of ``neuroflock reproduce --profile quick``'s time with the same claim verdicts
(the evaluations are seeded).

Usage: python studies/quick_claims.py OUT [--workers 2]

OUT/index.html's claims section judges each claim twice, side by side: for the
paper-style models and for each scenario's recommended model (the catalogue's).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from neuroflock.workflows.reproduce.orchestrate import reproduce
from neuroflock.workflows.reproduce.profiles import PROFILES

ONLY = ("basic", "collision", "collision_n35", "obstacles", "obstacles_m10", "predator")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    quick = PROFILES["quick"]
    profile = dataclasses.replace(quick, sizes=(), robustness_sweeps=(), chain_check=False)
    start = time.time()
    print(reproduce(profile, args.out, only=ONLY, workers=args.workers))
    print(f"wall {time.time() - start:.0f} s")


# Worker processes re-import this file: the guard keeps them from starting it again.
if __name__ == "__main__":
    main()
