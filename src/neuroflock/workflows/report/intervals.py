"""The report's statistics: 95% intervals of the quantities its claims test.

Student t intervals from a row's per-run mean, SD and number of runs (paired over runs
where the evaluation stored the paired differences), Wilson intervals for collision
rates over states, and the bias-corrected bootstrap intervals ``compare_plants``
stores for Fig. 5.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

Z95 = 1.959963984540054
"""The standard normal quantile of 97.5% (two-sided 95% intervals)."""


@dataclass(frozen=True)
class Interval:
    """An estimate with its two-sided 95% interval over ``n`` samples.

    NaN bounds mean the interval could not be computed (too few samples, or the
    evaluation stored too little); :attr:`known` says which.
    """

    value: float
    lo: float
    hi: float
    n: int | None
    method: str

    @property
    def known(self) -> bool:
        """Whether both bounds are finite numbers."""
        return math.isfinite(self.lo) and math.isfinite(self.hi)

    def scaled(self, factor: float) -> Interval:
        """The same interval times ``factor > 0`` (a relative difference)."""
        return Interval(
            self.value * factor, self.lo * factor, self.hi * factor, self.n, self.method
        )


NAN = float("nan")


def finite(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def t_interval(mean: Any, sd: Any, n: Any) -> Interval:
    """Student t 95% interval of a mean of ``n`` values from their population SD.

    ``sd`` is the ddof = 0 SD the metrics store; the sample SD is ``sd * sqrt(n / (n -
    1))``, so the standard error ``s / sqrt(n)`` is ``sd / sqrt(n - 1)``.
    """
    if not finite(mean):
        return Interval(NAN, NAN, NAN, n if isinstance(n, int) else None, "t")
    if not (finite(sd) and isinstance(n, int) and n >= 2):
        return Interval(float(mean), NAN, NAN, n if isinstance(n, int) else None, "t")
    from scipy.stats import t

    half = float(t.ppf(0.975, n - 1)) * float(sd) / math.sqrt(n - 1)
    return Interval(float(mean), float(mean) - half, float(mean) + half, n, "t")


def welch_interval(m1: Any, sd1: Any, n1: Any, m2: Any, sd2: Any, n2: Any) -> Interval:
    """Welch t 95% interval of ``m1 - m2`` for two independent means (population SDs).

    Used only where an evaluation stored no paired differences: pairing over the
    shared initial states would give a narrower interval.
    """
    if not (finite(m1) and finite(m2)):
        return Interval(NAN, NAN, NAN, None, "Welch t")
    diff = float(m1) - float(m2)
    ok = all(finite(s) for s in (sd1, sd2)) and all(isinstance(n, int) and n >= 2 for n in (n1, n2))
    if not ok:
        return Interval(diff, NAN, NAN, n1 if isinstance(n1, int) else None, "Welch t")
    from scipy.stats import t

    v1, v2 = float(sd1) ** 2 / (n1 - 1), float(sd2) ** 2 / (n2 - 1)  # squared std errors
    if v1 + v2 == 0:
        return Interval(diff, diff, diff, min(n1, n2), "Welch t")
    df = (v1 + v2) ** 2 / (v1**2 / (n1 - 1) + v2**2 / (n2 - 1))
    half = float(t.ppf(0.975, df)) * math.sqrt(v1 + v2)
    return Interval(diff, diff - half, diff + half, min(n1, n2), "Welch t")


def wilson_interval(k: Any, n: Any) -> Interval:
    """Wilson 95% interval of a rate of ``k`` events in ``n`` trials.

    Unlike the normal interval it stays inside [0, 1] and is not empty at k = 0, where
    its upper end is about 3.84 / (n + 3.84).
    """
    if not (isinstance(k, int) and isinstance(n, int) and n > 0 and 0 <= k <= n):
        return Interval(NAN, NAN, NAN, n if isinstance(n, int) else None, "Wilson")
    p = k / n
    z2 = Z95 * Z95
    den = 1 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    return Interval(p, max(0.0, centre - half), min(1.0, centre + half), n, "Wilson")


def mean_interval(row: Mapping[str, Any], key: str) -> Interval:
    """t interval of the mean of ``key`` (``final_diameter`` or ``final_vc``) of a row."""
    return t_interval(row.get(f"{key}_mean"), row.get(f"{key}_sd"), row.get("runs"))


def states(row: Mapping[str, Any]) -> int | None:
    """Closed-loop states a row's collision rates count: runs x control steps.

    Collisions exclude the initial state, so every run contributes ``control_steps``.
    """
    runs, steps = row.get("runs"), row.get("control_steps")
    if isinstance(runs, int) and isinstance(steps, int):
        return runs * steps
    return None


def rate_interval(row: Mapping[str, Any], kind: str) -> Interval:
    """Wilson interval of a row's ``kind`` (``ic``, ``oc``, ``pc``) rate per state.

    States of one run are not independent (collisions cluster in time), so this
    interval is narrower than one over runs would be; the header says so.
    """
    iv = wilson_interval(row.get(f"{kind}_count"), states(row))
    if not math.isfinite(iv.value) and finite(row.get(f"{kind}percent")):
        return Interval(float(row[f"{kind}percent"]), NAN, NAN, None, "Wilson")
    return iv


def difference(ev: Mapping[str, Any], a: str, b: str, key: str) -> Interval:
    """Interval of mean ``key`` of controller ``a`` minus controller ``b``.

    Paired over runs (run i of both starts from the same state) when the evaluation
    stored the paired differences, as :func:`~neuroflock.workflows.evaluate.evaluate`
    does; else Welch's unpaired interval from the two rows.
    """
    paired = (ev.get("stats") or {}).get("paired") or {}
    sign = 1.0
    entry = (paired.get(f"{a} - {b}") or {}).get(key)
    if entry is None:
        entry, sign = (paired.get(f"{b} - {a}") or {}).get(key), -1.0
    if isinstance(entry, Mapping) and finite(entry.get("mean")):
        iv = t_interval(sign * float(entry["mean"]), entry.get("sd"), entry.get("runs"))
        return Interval(iv.value, iv.lo, iv.hi, iv.n, "paired t")
    ra, rb = ev["rows"][a], ev["rows"][b]
    return welch_interval(
        ra.get(f"{key}_mean"),
        ra.get(f"{key}_sd"),
        ra.get("runs"),
        rb.get(f"{key}_mean"),
        rb.get(f"{key}_sd"),
        rb.get("runs"),
    )


def relative_difference(ev: Mapping[str, Any], a: str, b: str, key: str) -> Interval:
    """:func:`difference` as a fraction of ``b``'s mean (``b``'s own spread ignored)."""
    ref = ev["rows"][b].get(f"{key}_mean")
    iv = difference(ev, a, b, key)
    if not finite(ref) or ref <= 0:
        return Interval(NAN, NAN, NAN, iv.n, iv.method)
    return iv.scaled(1.0 / float(ref))


def fig5_interval(entry: Mapping[str, Any], key: str) -> Interval:
    """The bias-corrected Fig. 5 mean with its stored bootstrap interval.

    ``KEY_corrected`` and ``KEY_ci95`` come from
    :func:`~neuroflock.workflows.compare_plants.mean_abs_estimate`. Older fig5.json
    files have no ``KEY_corrected`` (or no interval at all): their ``KEY_ci95`` was a
    percentile interval of the upward-biased plug-in, which could miss its own estimate,
    so it is not shown; the estimate is then the plug-in value and the bounds unknown.
    """
    ci = entry.get(f"{key}_ci95")
    runs = entry.get("runs") if isinstance(entry.get("runs"), int) else None
    corrected = entry.get(f"{key}_corrected")
    if finite(corrected) and isinstance(ci, list) and len(ci) == 2 and all(finite(c) for c in ci):
        return Interval(float(corrected), float(ci[0]), float(ci[1]), runs, "bootstrap over runs")
    value = float(entry[key]) if finite(entry.get(key)) else NAN
    return Interval(value, NAN, NAN, runs, "bootstrap over runs")
