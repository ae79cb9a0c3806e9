"""What the safety filter's guarantee covers for a run config (docs/safety.md).

The filter's proof (no pair closer than ``dmin``, no agent within ``dmin`` of an
obstacle) rests on written-down assumptions. Two of them are properties of the run
config and can be checked before it runs: the plant is the point mass the exact check
simulates (assumption 4), and no unmodelled acceleration acts on the agents
(assumption 5: wind, actuation noise). A filtered run outside them still runs, but its
"IC 0" is a measurement, not the guarantee: :func:`filter_guarantee` says so, the run's
``metrics.json`` carries it (``guarantee``, ``guarantee_why``) and the report marks the
row.
"""

from __future__ import annotations

import sys
from typing import Any

PROVED = "proved"
"""``guarantee`` of a filtered run inside the filter's assumptions."""
NONE = "none"
"""``guarantee`` of a filtered run outside them: its counts are measured, not proved."""
_WARNED: set[str] = set()


def filter_guarantee(cfg: Any) -> tuple[str, str] | None:
    """``(guarantee, why)`` of a run config's safety filter; None without a filter.

    ``why`` names each broken assumption (empty when ``guarantee`` is ``proved``).
    """
    if cfg.safety.filter == "none":
        return None
    broken = []
    if cfg.plant.kind != "point":
        broken.append(
            f"the {cfg.plant.kind} plant (the proof covers the point mass only; "
            "docs/safety.md, assumption 4)"
        )
    q, s = cfg.perturb, cfg.safety
    disturbed = [n for n in ("wind", "actuation") if getattr(q, n) > 0]
    if q.wind > 0 and q.actuation == 0 and q.wind <= s.wind_bound:
        disturbed = []  # within the configured bound: the robust filter's case
        if q.wind_tau > 0:
            broken.append(
                "perturb.wind_tau > 0 (a time-varying wind: the filter's measured "
                "disturbance lags it by a control step; docs/safety.md, assumption 5)"
            )
        if q.observer > 0:
            broken.append(
                "perturb.observer > 0 with safety.wind_bound (the observer changes the "
                "filter's command after it; docs/safety.md, assumption 5)"
            )
    if disturbed:
        bound = f" beyond safety.wind_bound {s.wind_bound:g}" if q.wind > s.wind_bound else ""
        broken.append(
            f"perturb.{' and perturb.'.join(disturbed)} > 0{bound} (an unmodelled "
            "acceleration; docs/safety.md, assumption 5)"
        )
    if s.sensing == "agent" and q.dropout > 0:
        broken.append(
            "perturb.dropout > 0 with safety.sensing = 'agent' (a lost neighbour is not "
            "sensed at all; docs/safety.md, assumption 6)"
        )
    return (NONE, "; ".join(broken)) if broken else (PROVED, "")


def guarantee_entries(cfg: Any) -> dict[str, str]:
    """``metrics.json`` entries of :func:`filter_guarantee` (empty without a filter)."""
    found = filter_guarantee(cfg)
    if found is None:
        return {}
    return {"guarantee": found[0], "guarantee_why": found[1]}


def warn_without_guarantee(cfg: Any) -> None:
    """One stderr line, once per process and reason, for a filter outside its proof."""
    found = filter_guarantee(cfg)
    if found is None or found[0] == PROVED or found[1] in _WARNED:
        return
    _WARNED.add(found[1])
    print(
        f"neuroflock: warning: the safety filter's guarantee does not hold for {found[1]}: "
        "its IC and OC counts are measured, not proved (metrics.json: guarantee = none)",
        file=sys.stderr,
    )
