"""How far the golden closed loops move between x86-64 instruction sets.

XLA's CPU backend vectorises for the widest instruction set it may use (its
``--xla_cpu_max_isa`` flag caps it), and a different vector width sums in a different
order: the float32 round-off of a closed loop differs from one CPU to another, and a
loop through an optimiser (CMPC, DMPC) amplifies it. This study flies every case of
``tests/test_golden.py`` once per instruction set, each in its own process, and prints
per quantity the largest relative spread between them (and against the stored record,
which came from another machine), beside the effect of small real changes of
behaviour (a gain moved by 1%, one MPC iteration fewer). The golden test's tolerances
(``tests/golden/tolerances.json``) are written from it::

    python studies/golden_spread.py --isas SSE4_2,AVX,AVX2 --out runs/golden-spread
    python studies/golden_spread.py --from runs/golden-spread --write-tolerances

``--write-tolerances`` keeps each controller's tolerance of a quantity at FACTOR
(default 20) times the largest spread measured for it over that controller's cases,
never below the float32 floor, and checks that every perturbation still moves some
quantity of its case by more than its tolerance.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

# (name, case, config overrides): real behaviour changes the golden test must catch.
PERTURBATIONS = (
    ("cmpc omega x1.01", "basic/cmpc", {"cmpc.omega": 2020.0}),
    ("cmpc iterations 24", "basic/cmpc", {"cmpc.iterations": 24}),
    ("dmpc omega x1.01", "collision/dmpc", {"dmpc.omega": 151.5}),
    ("reynolds cohesion x1.01", "basic/reynolds", {"reynolds.cohesion": 0.303}),
    ("cmpc step x1.01", "predator/cmpc", {"cmpc.step": 0.0404}),
)


def _fly_all(out: Path, perturbed: bool) -> None:
    """Fly every golden case (and, with ``perturbed``, every perturbation) into ``out``."""
    import test_golden as g
    from neuroflock.learning.modelio import save_model

    tmp = Path(tempfile.mkdtemp(prefix="golden-models-"))

    def model_dir(scenario: str) -> str:
        return str(save_model(tmp / scenario, g.make_model("dnn", scenario)))

    got = {}
    for s in g.SCENARIOS:
        for c in g.CONTROLLERS:
            got[f"{s}/{c}"] = g.fly(s, c, model_dir)
            print(f"  {s}/{c}", flush=True)
    if perturbed:
        for name, case, overrides in PERTURBATIONS:
            s, c = case.split("/")
            got[f"perturbed:{name}"] = g.fly(s, c, model_dir, overrides)
            print(f"  {name}", flush=True)
    out.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")


def _rel(a: float, b: float, floor: float) -> float:
    if math.isnan(a) and math.isnan(b):
        return 0.0
    return abs(a - b) / max(abs(a), abs(b), floor)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--isas", default="SSE4_2,AVX,AVX2", help="comma-separated max ISAs")
    ap.add_argument("--out", default="runs/golden-spread")
    ap.add_argument("--from", dest="src", default="", help="read an --out folder instead")
    ap.add_argument("--factor", type=float, default=20.0)
    ap.add_argument("--write-tolerances", action="store_true")
    ap.add_argument("--_child", default="", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        _fly_all(Path(args._child), perturbed=os.environ.get("GOLDEN_PERTURB") == "1")
        return
    import test_golden as g

    folder = Path(args.src or args.out)
    if not args.src:
        folder.mkdir(parents=True, exist_ok=True)
        for i, isa in enumerate(args.isas.split(",")):
            env = dict(os.environ, XLA_FLAGS=f"--xla_cpu_max_isa={isa}")
            env["GOLDEN_PERTURB"] = "1" if i == 0 else "0"
            print(f"[{isa}]", flush=True)
            subprocess.run(
                [sys.executable, __file__, "--_child", str(folder / f"{isa}.json")],
                env=env,
                check=True,
            )
    runs = {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}
    perturbed = next((r for r in runs.values() if any(k.startswith("perturbed:") for k in r)), {})
    old = json.loads(g.GOLDEN.read_text()) if g.GOLDEN.exists() else {}
    if old:
        runs["stored"] = old
    names = sorted(runs)
    cases = sorted(k for k in runs[names[0]] if not k.startswith("perturbed:"))
    # Per controller: Reynolds and the DNC move by float32 round-off only, the MPCs'
    # optimiser amplifies it by 1e3-1e5; one tolerance for both would be loose for one.
    spread: dict[str, dict[str, float]] = {}
    for case in cases:
        ctrl = case.split("/")[1]
        for q in runs[names[0]][case]:
            # (a record from older code may lack the newer quantities)
            vals = [runs[n][case][q] for n in names if q in runs[n].get(case, {})]
            s = max(_rel(a, b, g.ABS_FLOOR) for a in vals for b in vals)
            spread.setdefault(ctrl, {})[q] = max(spread.get(ctrl, {}).get(q, 0.0), s)
    quantities = sorted({q for per in spread.values() for q in per})
    print(f"\nlargest relative spread per controller over its cases, between {', '.join(names)}:")
    print(f"  {'quantity':24s} " + " ".join(f"{c:>9s}" for c in sorted(spread)))
    for q in quantities:
        row = " ".join(f"{spread[c].get(q, 0.0):9.1e}" for c in sorted(spread))
        print(f"  {q:24s} {row}")
    tol = {
        c: {q: max(args.factor * s, g.RTOL_FLOOR) for q, s in per.items()}
        for c, per in spread.items()
    }
    print(f"\nperturbations (the quantity that moves most against its tolerance, x{args.factor}):")
    caught_all = True
    for name, case, _ in PERTURBATIONS:
        key = f"perturbed:{name}"
        if key not in perturbed:
            continue
        t = tol[case.split("/")[1]]
        base = perturbed[case]
        moves = {q: _rel(perturbed[key][q], base[q], g.ABS_FLOOR) for q in base}
        q = max(moves, key=lambda k: moves[k] / t[k])
        caught = moves[q] > t[q]
        caught_all &= caught
        verdict = "caught" if caught else "MISSED"
        ratio = moves[q] / t[q]
        print(f"  {name:26s} {q:20s} {moves[q]:.2e} (tol {t[q]:.1e}, x{ratio:.0f}) {verdict}")
    if args.write_tolerances:
        if not caught_all:
            sys.exit("not writing tolerances: a perturbation would pass the golden test")
        g.TOLERANCES.write_text(json.dumps(tol, indent=1, sort_keys=True) + "\n")
        print(f"wrote {g.TOLERANCES}")


if __name__ == "__main__":
    main()
