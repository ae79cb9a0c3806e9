"""Regenerate the documentation's results pages (docs/results/) from result folders.

    python scripts/results_pages.py runs/report                      # a reproduce folder
    python scripts/results_pages.py runs/report --robustness runs/robust/basic100 \
        --robustness runs/robust/collision100 --safety runs/safety

REPORT is what ``neuroflock reproduce`` wrote (its ``eval/*/evaluation.json``, figures
and ``stamp.json``): it gives ``index.md`` and, without ``--robustness``, the
robustness page from its own sweeps. ``--robustness DIR`` (repeatable) takes a folder
of ``neuroflock evaluate --sweep`` (``bash scripts/robustness.sh``); ``--safety DIR`` a
folder of ``python studies/safety_table.py run DIR/rows.jsonl``. Figures go to
``docs/results/img/``. The logic is :mod:`neuroflock.workflows.report.markdown`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neuroflock.workflows.report.markdown import write_results_pages

DOCS = Path(__file__).resolve().parents[1] / "docs" / "results"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, nargs="?", help="a neuroflock reproduce folder")
    ap.add_argument("--robustness", type=Path, action="append", default=[], help="sweep folder")
    ap.add_argument("--safety", type=Path, action="append", default=[], help="safety folder")
    ap.add_argument("--out", type=Path, default=DOCS, help="pages folder (docs/results)")
    args = ap.parse_args(argv)
    for folder in [args.report, *args.robustness, *args.safety]:
        if folder is not None and not folder.is_dir():
            ap.error(f"{folder} is not a folder")
    for page in write_results_pages(args.out, args.report, args.robustness, args.safety):
        print(f"wrote {page}")


if __name__ == "__main__":
    main()
