"""Print the Markdown table of the shipped models' held-out figures (README, docs/results.md).

    python scripts/shipped_table.py

Every number comes from the models' own model.json (``held_out``, ``provenance``),
written by scripts/ship_model.py from the named evaluation folder.
"""

from __future__ import annotations

from neuroflock.learning.modelio import read_meta, shipped_models


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.2f}%"


def main() -> None:
    head = (
        "| model | scenario | D | CMPC D | over CMPC | IC | CMPC IC | OC / PC | CMPC OC / PC "
        "| runs | training min |"
    )
    print(head)
    print("|---" * (head.count("|") - 1) + "|")
    for name, folder in shipped_models().items():
        doc = read_meta(folder)
        h, prov = doc.get("held_out") or {}, doc.get("provenance") or {}
        d, c = h.get("diameter"), h.get("cmpc_diameter")
        gap = f"{100 * (d / c - 1):+.1f}%" if d and c else "-"
        hazard = h.get("oc_rate", h.get("pc_rate"))
        cmpc_hazard = h.get("cmpc_oc_rate", h.get("cmpc_pc_rate"))
        wall = prov.get("training_wall_seconds")
        print(
            f"| {name} | {h.get('scenario', doc['scenario']['name'])} | "
            f"{d:.2f} | {c:.2f} | {gap} | {_pct(h.get('ic_rate'))} | "
            f"{_pct(h.get('cmpc_ic_rate'))} | {_pct(hazard)} | {_pct(cmpc_hazard)} | "
            f"{h.get('runs', '-')} | {'-' if wall is None else f'{wall / 60:.0f}'} |"
        )


if __name__ == "__main__":
    main()
