"""Print a robustness sweep folder's tables as one Markdown section and copy its curves
into docs/robustness/ (the 100-run sections of docs/robustness.md).

    python scripts/robustness_doc.py runs/robust/basic100 basic100 "basic, 30 agents"

FOLDER is what ``bash scripts/robustness.sh SCEN RUNS FOLDER CONTROLLERS`` wrote (its
``robustness_KIND.md`` and ``.png`` for each sweep kind); NAME prefixes the copied
figures (``docs/robustness/NAME_KIND.png``); TITLE heads the section. The tables are
printed as the sweep wrote them: nothing is recomputed here.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

KINDS = ("noise", "delay", "dropout", "wind", "actuation")
DOCS = Path(__file__).resolve().parents[1] / "docs" / "robustness"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("name")
    ap.add_argument("title")
    args = ap.parse_args()
    found = [k for k in KINDS if (args.folder / f"robustness_{k}.md").exists()]
    if not found:
        sys.exit(f"{args.folder}: no robustness_KIND.md (run scripts/robustness.sh first)")
    print(f"## Measured: {args.title}\n")
    for kind in found:
        print(f"### {kind}\n")
        print((args.folder / f"robustness_{kind}.md").read_text().rstrip() + "\n")
        png = args.folder / f"robustness_{kind}.png"
        if png.exists():
            target = DOCS / f"{args.name}_{kind}.png"
            shutil.copyfile(png, target)
            print(f"![metrics against {kind}](robustness/{target.name})\n")


if __name__ == "__main__":
    main()
