"""Wall time of DAgger rounds late in a run, with and without the pool's glibc settings.

Copies a model folder with kept DAgger rounds (``neuroflock train --dagger K``) twice
and extends each copy by ``--extra`` rounds in a fresh ``neuroflock train`` process:
once with this shell's environment, once with
:data:`neuroflock.workflows.pool.MALLOC_ENV` (every allocation from the heap, freed
memory kept). Prints each new round's ``wall_seconds`` (from its ``round.json``) and
the median of all but the first new round (the first compiles). The train flags after
``--`` must be the ones the rounds were made with (else the kept rounds do not match).

    python benchmarks/dagger_round_cost.py runs/data/obstacles-d35 \\
        runs/models/obstacles-dnn-d35 --extra 4 -- --lr 1e-3 --lr-schedule cosine \\
        --epochs 30 --epoch-steps 2000 --val-max 200000 --dagger-runs 10 \\
        --dagger-epochs 2 --hazard-weight 10 --hazard-radius 4
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from neuroflock.workflows.pool import MALLOC_ENV


def extend(data: Path, model: Path, extra: int, flags: list[str], env: dict[str, str]) -> list:
    """Wall seconds of the ``extra`` rounds added to a copy of ``model``."""
    kept = len(list((model / "dagger").glob("round-*/round.json")))
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "model"
        shutil.copytree(model, out)
        cmd = ["neuroflock", "train", str(data), *flags, "--dagger", str(kept + extra)]
        subprocess.run([*cmd, "--out", str(out), "--quiet"], env=env, check=True)
        rounds = range(kept + 1, kept + extra + 1)
        return [
            json.loads((out / "dagger" / f"round-{r:03d}" / "round.json").read_text())[
                "wall_seconds"
            ]
            for r in rounds
        ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path)
    ap.add_argument("model", type=Path, help="a model folder with kept DAgger rounds")
    ap.add_argument("--extra", type=int, default=4, help="rounds to add (at least 2)")
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    args, flags = ap.parse_args(argv[:cut]), argv[cut + 1 :]  # train flags after --
    plain = {k: v for k, v in os.environ.items() if k not in MALLOC_ENV}
    for label, env in (("glibc defaults", plain), ("MALLOC_ENV", {**plain, **MALLOC_ENV})):
        walls = extend(args.data, args.model, args.extra, flags, env)
        med = statistics.median(walls[1:]) if len(walls) > 1 else float("nan")
        print(f"{label}: rounds {walls} s; median after the first {med:.1f} s", flush=True)


if __name__ == "__main__":
    main()
