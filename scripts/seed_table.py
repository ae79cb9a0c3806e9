"""Mean and SD over training seeds of evaluation rows (``metrics.csv``), as a markdown table.

Usage: python scripts/seed_table.py LABEL=EVAL[,EVAL...] [LABEL=...] [--controller NAME]
    [--columns final_diameter_mean,ic_rate,...]

Each LABEL names a group of evaluation folders (one per training seed, written by
``neuroflock evaluate``); the row of each folder's ``metrics.csv`` whose controller
matches ``--controller`` (a substring; default: the folder's only ``dnc-`` row) is
taken, and the table gives every seed's value and their mean and SD (sample SD, n - 1)
per column. Rates print as percentages. A folder without such a row is an error.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

DEFAULT_COLUMNS = (
    "final_diameter_mean",
    "final_vc_mean",
    "ic_rate",
    "oc_rate",
    "pc_rate",
    "components_final_mean",
    "target_arrived_fraction",
)


def _row(folder: Path, controller: str) -> dict[str, str]:
    path = folder / "metrics.csv"
    if not path.is_file():
        raise SystemExit(f"{path}: no metrics.csv (not an evaluation folder)")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    pick = [
        r
        for r in rows
        if (controller in r["controller"] if controller else r["controller"].startswith("dnc-"))
    ]
    if len(pick) != 1:
        names = ", ".join(r["controller"] for r in rows)
        raise SystemExit(f"{path}: {len(pick)} rows match {controller or 'dnc-'!r} ({names})")
    return pick[0]


def _fmt(column: str, value: float) -> str:
    return f"{100 * value:.2f}%" if column.endswith("_rate") else f"{value:.4g}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("groups", nargs="+", help="LABEL=EVAL[,EVAL...]")
    ap.add_argument("--controller", default="", help="substring of the row's controller")
    ap.add_argument("--columns", default=",".join(DEFAULT_COLUMNS))
    args = ap.parse_args(argv)
    columns = [c for c in args.columns.split(",") if c]
    print("| setting | column | " + " | ".join(["seeds", "mean", "SD"]) + " |")
    print("|---|---|---|---|---|")
    for group in args.groups:
        label, _, folders = group.partition("=")
        if not folders:
            raise SystemExit(f"{group!r}: want LABEL=EVAL[,EVAL...]")
        rows = [_row(Path(f), args.controller) for f in folders.split(",")]
        for col in columns:
            cells = [r.get(col, "") for r in rows]
            if not all(cells):
                continue  # a column the scenario has not (pc_rate without a predator)
            vals = [float(c) for c in cells]
            sd = statistics.stdev(vals) if len(vals) > 1 else float("nan")
            each = " / ".join(_fmt(col, v) for v in vals)
            print(
                f"| {label} | {col} | {each} | {_fmt(col, statistics.fmean(vals))} | "
                f"{_fmt(col, sd)} |"
            )
    sys.stdout.flush()


if __name__ == "__main__":
    main()
