"""The page's building blocks: numbers as table text, escaped HTML, headed blocks and
sections that vanish without content, embedded images.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from neuroflock.workflows.report.intervals import Interval, finite


def num(v: Any, rate: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if rate:
        return f"{100 * v:.2f}%"
    return str(v) if isinstance(v, int) else f"{v:.4f}"


def fixed(v: float, digits: int) -> str:
    return "-" if not math.isfinite(v) else f"{v:.{digits}f}"


def bounds(iv: Interval, fmt: Callable[[float], str] | None = None) -> str:
    """``[lo, hi]`` of an interval in the format of its estimate, or '-' when unknown."""
    if not iv.known:
        return "-"
    f = fmt or num
    return f"[{f(iv.lo)}, {f(iv.hi)}]"


def pct(v: float) -> str:
    return "-" if not math.isfinite(v) else f"{100 * v:+.1f}%"


def percent(v: float) -> str:
    return num(v, rate=True)


def with_bounds(iv: Interval, fmt: Callable[[float], str]) -> str:
    """``estimate [lo, hi]`` (just the estimate when the interval is unknown)."""
    if not math.isfinite(iv.value):
        return "-"
    return fmt(iv.value) + (f" {bounds(iv, fmt)}" if iv.known else "")


def fragmented(row: Mapping[str, Any]) -> bool:
    """Whether some run of a row ended in more than one connected group of agents.

    Every run has at least one component, so a mean above 1 means some run had more.
    """
    c = row.get("components_final_mean")
    return finite(c) and c > 1.0 + 1e-9


def components_cell(row: Mapping[str, Any]) -> str:
    text = num(row.get("components_final_mean"))
    if fragmented(row):
        text += (
            ' <span class="frag" title="at least one run ended in more than one '
            'connected group">fragmented</span>'
        )
    return f"<td>{text}</td>"


def esc(text: Any) -> str:
    return html.escape(str(text))


def html_block(title: str, body: str, level: int = 3) -> str:
    """A heading with its content, or '' when there is no content: no empty headings."""
    if not body.strip():
        return ""
    return f"<h{level}>{esc(title)}</h{level}>{body}"


def html_section(ident: str, title: str, body: str) -> str:
    """A ``<section>`` with an ``<h2>``, or '' without content: no empty sections."""
    if not body.strip():
        return ""
    return f'<section id="{ident}"><h2>{esc(title)}</h2>{body}</section>'


def d4(v: float) -> str:
    return fixed(v, 4)


def d5(v: float) -> str:
    return fixed(v, 5)


def img(path: Path, alt: str) -> str:
    if not path.exists():
        return f"<p><em>missing: {esc(path.name)}</em></p>"
    mime = {"png": "image/png", "gif": "image/gif", "svg": "image/svg+xml"}[path.suffix[1:]]
    data = base64.b64encode(path.read_bytes()).decode()
    return f'<img alt="{esc(alt)}" src="data:{mime};base64,{data}">'


NO_GUARANTEE_TITLE = "safety filter outside its assumptions: collision counts measured, not proved"
"""Tooltip of the mark on a row whose ``metrics.json`` says ``guarantee = none``."""


def row_name(label: str, row: Mapping[str, Any] | None) -> str:
    """A row's label as HTML, marked with a dagger when its filter has no guarantee
    (a quadrotor or a wind outside the proof: ``guarantee_why`` in the tooltip)."""
    if not row or row.get("guarantee") != "none":
        return esc(label)
    why = str(row.get("guarantee_why") or NO_GUARANTEE_TITLE)
    return f"{esc(label)} <span class='no-guarantee' title='{esc(why)}'>&dagger;</span>"
