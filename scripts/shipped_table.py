"""Print the Markdown table of the shipped models' held-out figures, or write it into
README.md between its ``<!-- models:start -->`` and ``<!-- models:end -->`` markers.

    python scripts/shipped_table.py            # print it
    python scripts/shipped_table.py --readme   # rewrite README.md's table

Every number comes from the models' own model.json (``held_out``, ``provenance``),
written by scripts/ship_model.py from the named evaluation folder.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from neuroflock.learning.modelio import read_meta, shipped_models

README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- models:start -->", "<!-- models:end -->"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def table() -> list[str]:
    """The table's lines, one row per shipped model (every number from its model.json)."""
    head = (
        "| model | scenario | D | CMPC D | over CMPC | IC | CMPC IC | OC / PC | CMPC OC / PC "
        "| runs | training min |"
    )
    lines = [head, "|---" * (head.count("|") - 1) + "|"]
    for name, folder in shipped_models().items():
        doc = read_meta(folder)
        h, prov = doc.get("held_out") or {}, doc.get("provenance") or {}
        d, c = h.get("diameter"), h.get("cmpc_diameter")
        gap = f"{100 * (d / c - 1):+.1f}%" if d and c else "-"
        hazard = h.get("oc_rate", h.get("pc_rate"))
        cmpc_hazard = h.get("cmpc_oc_rate", h.get("cmpc_pc_rate"))
        wall = prov.get("training_wall_seconds")
        lines.append(
            f"| {name} | {h.get('scenario', doc['scenario']['name'])} | "
            f"{d:.2f} | {c:.2f} | {gap} | {_pct(h.get('ic_rate'))} | "
            f"{_pct(h.get('cmpc_ic_rate'))} | {_pct(hazard)} | {_pct(cmpc_hazard)} | "
            f"{h.get('runs', '-')} | {'-' if wall is None else f'{wall / 60:.0f}'} |"
        )
    return lines


def readme_with_table(text: str) -> str:
    """``text`` (README.md) with the table between its markers replaced."""
    if START not in text or END not in text:
        raise SystemExit(f"README.md has no {START} ... {END} markers")
    body = "\n".join([START, *table(), END])
    return re.sub(re.escape(START) + ".*?" + re.escape(END), lambda _: body, text, flags=re.S)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", action="store_true", help="rewrite README.md's table")
    if ap.parse_args().readme:
        README.write_text(readme_with_table(README.read_text()))
        print(f"wrote {README}")
    else:
        print("\n".join(table()))


if __name__ == "__main__":
    main()
