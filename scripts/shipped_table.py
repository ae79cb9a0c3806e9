"""Print the Markdown table of the model catalogue, or write it into README.md (or any
Markdown file) between its ``<!-- models:start -->`` and ``<!-- models:end -->`` markers.

    python scripts/shipped_table.py                # print it
    python scripts/shipped_table.py --readme       # rewrite README.md's table
    python scripts/shipped_table.py --write FILE   # rewrite FILE's table

One row per catalogue entry (neuroflock.learning.catalogue) in its order: the models and
the ensembles, each scenario's recommended entry in bold. Every model's number comes
from its own model.json (``held_out``, ``provenance``), written by scripts/ship_model.py
from the named evaluation folder; an ensemble's from the catalogue (the evaluation it
names). A file without the markers is an error.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from neuroflock.learning import catalogue
from neuroflock.learning.modelio import read_meta, shipped_models

README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- models:start -->", "<!-- models:end -->"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def _row(e: catalogue.Entry, h: dict[str, Any], wall: float | None) -> str:
    d, c = h.get("diameter"), h.get("cmpc_diameter")
    gap = f"{100 * (d / c - 1):+.1f}%" if d and c else "-"
    hazard = h.get("oc_rate", h.get("pc_rate"))
    cmpc_hazard = h.get("cmpc_oc_rate", h.get("cmpc_pc_rate"))
    name = f"`{e.name}`"
    if catalogue.RECOMMENDED.get(e.scenario) == e.name:
        name = f"**{name}** (recommended)"
    what = e.about + (f" ({', '.join(e.members)})" if e.members else "")
    num = (lambda v: f"{v:.2f}") if d else (lambda v: "-")
    return (
        f"| {name} | {e.scenario} | {e.role} | {what} | {num(d)} | {num(c)} | {gap} | "
        f"{_pct(h.get('ic_rate'))} | {_pct(h.get('cmpc_ic_rate'))} | {_pct(hazard)} | "
        f"{_pct(cmpc_hazard)} | {h.get('runs', '-')} | "
        f"{'-' if wall is None else f'{wall / 60:.0f}'} |"
    )


def table() -> list[str]:
    """The table's lines, one row per catalogue entry (members after their ensemble)."""
    head = (
        "| model | scenario | role | what | D | CMPC D | over CMPC | IC | CMPC IC | OC / PC "
        "| CMPC OC / PC | runs | training min |"
    )
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    shipped = shipped_models()
    for e in catalogue.ENTRIES:
        if e.is_ensemble:
            lines.append(_row(e, dict(e.held_out), None))
        elif e.name in shipped:
            doc = read_meta(shipped[e.name])
            wall = (doc.get("provenance") or {}).get("training_wall_seconds")
            lines.append(_row(e, doc.get("held_out") or {}, wall))
    return lines


def readme_with_table(text: str) -> str:
    """``text`` (README.md or another page) with the table between its markers replaced."""
    if START not in text or END not in text:
        raise SystemExit(f"no {START} ... {END} markers")
    body = "\n".join([START, *table(), END])
    return re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: body, text, flags=re.S)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", action="store_true", help="rewrite README.md's table")
    ap.add_argument("--write", metavar="FILE", type=Path, help="rewrite FILE's table")
    args = ap.parse_args()
    path = README if args.readme else args.write
    if path is None:
        print("\n".join(table()))
        return
    path.write_text(readme_with_table(path.read_text()))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
