"""Print the Markdown tables of one `neuroflock reproduce` folder (docs/results.md).

    python scripts/profile_table.py runs/paper-3h

Three tables, every number read from the folder: the wall time of each invocation
(``wall.json``), each model's training wall time against its budget (the model's
``provenance``; SPEC section 4: DNN 15 min, LSTM 30 min), and per evaluation every
controller's final diameter, its gap to CMPC's, VC and the IC / OC / PC rates, a model
trained with several seeds as the mean (SD) over its seeds (the worst seed's rates), and
the seeds' ensemble (``dnc-A+B+C``) as a row of its own.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from neuroflock.workflows.report.tables import SEED_SUFFIX, seed_groups

BUDGET_MIN = {"dnn": 15.0, "lstm": 30.0}


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def _wall(root: Path) -> None:
    entries = json.loads((root / "wall.json").read_text())["invocations"]
    print("| invocation started | workers | finished | wall min |\n|---|---|---|---|")
    for e in entries:
        print(f"| {e['started']} | {e['workers']} | {e['finished']} | {e['seconds'] / 60:.1f} |")
    print(f"| all | | | **{sum(e['seconds'] for e in entries) / 60:.1f}** |\n")


def _training(root: Path) -> None:
    print("| model | arch | DAgger rounds | training min | budget min |\n|---|---|---|---|---|")
    for meta_path in sorted((root / "models").glob("*/model/model.json")):
        meta = json.loads(meta_path.read_text())
        arch = meta["architecture"]["arch"]
        wall = meta.get("provenance", {}).get("training_wall_seconds")
        done = (meta_path.parent.parent / "stage.json").exists()
        mins = "-" if wall is None else f"{wall / 60:.1f}"
        print(
            f"| {meta_path.parent.parent.name}{'' if done else ' (unfinished)'} | {arch} | "
            f"{len(meta.get('dagger', []))} | {mins} | {BUDGET_MIN.get(arch, '-')} |"
        )
    print()


def _hazard(row: dict) -> float | None:
    """The OC rate with obstacles, the PC rate with a predator, else None."""
    key = {"obstacles": "oc_rate", "predator": "pc_rate"}.get(row.get("scenario", ""))
    return None if key is None else row.get(key)


def _evaluations(root: Path) -> None:
    for path in sorted((root / "eval").glob("*/evaluation.json")):
        rows = json.loads(path.read_text())["rows"]
        cmpc = rows.get("cmpc", {}).get("final_diameter_mean")
        print(f"**{path.parent.name}** ({next(iter(rows.values()))['runs']} runs)\n")
        print(
            "| controller | seeds | D | over CMPC | VC | IC | OC / PC |\n"
            "|---|---|---|---|---|---|---|"
        )
        groups = seed_groups(rows)
        # A seed's row joins its group; an ensemble of the seeds (dnc-A+B+C) stays a row.
        seeded = {
            label
            for label in rows
            if (m := SEED_SUFFIX.match(label)) and m.group("model") in groups
        }
        entries = [(label, [row]) for label, row in rows.items() if label not in seeded]
        entries += list(groups.items())
        for label, group in entries:
            d = np.array([r["final_diameter_mean"] for r in group])
            vc = np.array([r["final_vc_mean"] for r in group])
            sd = f" ({d.std(ddof=1):.2f})" if len(group) > 1 else ""
            gap = f"{100 * (d.mean() / cmpc - 1):+.1f}%" if cmpc and label != "cmpc" else "-"
            hz = [_hazard(r) for r in group]
            hz_txt = "-" if any(h is None for h in hz) else _pct(max(hz))
            print(
                f"| {label} | {len(group)} | {d.mean():.2f}{sd} | {gap} | {vc.mean():.4f} | "
                f"{_pct(max(r['ic_rate'] for r in group))} | {hz_txt} |"
            )
        print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path, help="a reproduce folder")
    root = ap.parse_args().root
    _wall(root)
    _training(root)
    _evaluations(root)


if __name__ == "__main__":
    main()
