"""Print the Markdown table of the model catalogue (README, docs/results.md).

    python scripts/shipped_table.py                # print it
    python scripts/shipped_table.py --write FILE   # fill FILE's marker block

One row per catalogue entry (neuroflock.learning.catalogue) in its order: the models and
the ensembles, each scenario's recommended entry in bold. Every model's number comes
from its own model.json (``held_out``, ``provenance``), written by scripts/ship_model.py
from the named evaluation folder; an ensemble's from the catalogue (the evaluation it
names). ``--write`` replaces what lies between the lines ``<!-- models-table -->`` and
``<!-- /models-table -->`` of FILE, and fails when FILE has no such block.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from neuroflock.learning import catalogue
from neuroflock.learning.modelio import read_meta, shipped_models

START, END = "<!-- models-table -->", "<!-- /models-table -->"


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


def table() -> str:
    """The catalogue's Markdown table, one line per entry (members after their ensemble)."""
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
    return "\n".join(lines)


def fill(text: str, block: str) -> str:
    """``text`` with its marker block's contents replaced by ``block``."""
    if START not in text or END not in text:
        raise SystemExit(f"no {START} ... {END} block to fill")
    before, rest = text.split(START, 1)
    _, after = rest.split(END, 1)
    return f"{before}{START}\n{block}\n{END}{after}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", metavar="FILE", help="fill FILE's models-table block")
    args = ap.parse_args()
    if args.write is None:
        print(table())
        return
    path = Path(args.write)
    path.write_text(fill(path.read_text(), table()))
    print(f"filled {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
