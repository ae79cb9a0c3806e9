"""Bootstrap confidence intervals and paired differences over runs (NumPy).

Runs are the unit of resampling: every controller of an evaluation starts from the
same initial states, so run i of controller A pairs with run i of controller B, and
the paired difference removes the variance the initial states share.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOOTSTRAP_SAMPLES = 2000


@dataclass(frozen=True)
class Estimate:
    """A mean over runs with its percentile bootstrap 95% confidence interval."""

    mean: float
    sd: float
    lo: float
    hi: float
    runs: int

    def as_dict(self) -> dict[str, float | int]:
        return {
            "mean": self.mean,
            "sd": self.sd,
            "ci95_lo": self.lo,
            "ci95_hi": self.hi,
            "runs": self.runs,
        }


def bootstrap_mean(
    values: np.ndarray, *, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> Estimate:
    """Mean of ``values (runs,)`` with a 95% percentile bootstrap interval (seeded).

    SD is the population SD (ddof = 0), as in the metrics.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        nan = float("nan")
        return Estimate(nan, nan, nan, nan, 0)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, size=(samples, v.size))
    means = v[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return Estimate(float(v.mean()), float(v.std()), float(lo), float(hi), int(v.size))


def paired_difference(a: np.ndarray, b: np.ndarray, *, seed: int = 0) -> Estimate:
    """Mean of ``a - b`` over paired runs ``(runs,)`` with its bootstrap 95% interval."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired runs need equal shapes, got {a.shape} and {b.shape}")
    return bootstrap_mean(a - b, seed=seed)
