"""Rewrite the names of renamed shipped models in Markdown files (the catalogue's
convention, neuroflock.learning.catalogue): seeds as ``ENSEMBLE-seedK``, the ensembles
by their own names.

    python scripts/rename_model_refs.py README.md docs/*.md

``obstacles-set-s0+obstacles-set-s1+obstacles-set`` -> ``obstacles-set`` (and the
predator's), then a single ``obstacles-set`` -> ``obstacles-set-seed2`` and
``predator-set`` -> ``predator-set-seed0`` (what those names were before they named the
ensembles), then the retired aliases (``catalogue.ALIASES``). A name inside a path
(``runs/models/obstacles-set-s0``) is a training folder and stays.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from neuroflock.learning.catalogue import ALIASES

_B, _A = r"(?<![\w/.-])", r"(?![\w-])"
ENSEMBLES = {
    "obstacles-set-s0+obstacles-set-s1+obstacles-set": "obstacles-set",
    "predator-set+predator-set-s1+predator-set-s2": "predator-set",
}
SINGLES = {"obstacles-set": "obstacles-set-seed2", "predator-set": "predator-set-seed0"}


def rename(text: str) -> str:
    """``text`` with every renamed model's old name replaced."""
    keep: list[str] = []
    for old, new in ENSEMBLES.items():
        # A placeholder, so that the single-name rule below leaves the ensemble alone.
        keep.append(new)
        text = re.sub(re.escape(old) + _A, f"\0{len(keep) - 1}\0", text)
    for old, new in {**SINGLES, **ALIASES}.items():
        text = re.sub(_B + re.escape(old) + _A, new, text)
    return re.sub("\0([0-9]+)\0", lambda m: keep[int(m[1])], text)


def main() -> None:
    for name in sys.argv[1:]:
        path = Path(name)
        text = path.read_text()
        new = rename(text)
        if new != text:
            path.write_text(new)
            print(f"rewrote {path}")


if __name__ == "__main__":
    main()
