"""Closed-loop trajectories as NumPy arrays (what the runner returns and files hold)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """A batch of closed-loop trajectories as NumPy arrays, batch first.

    - ``pos``, ``vel``: ``(B, S+1, n, d)`` at every time step, S = K * eta (index 0 is
      the initial state);
    - ``acc``: ``(B, K, n, d)`` bounded accelerations applied at each control step;
    - ``pred_pos``, ``pred_vel``: ``(B, S+1, P, d)``;
    - ``obstacles``: ``(B, M, 6)``; ``target``: ``(B, d)``;
    - ``dt``, ``eta``: time step and time steps per control step;
    - ``nonfinite``: ``None`` for a complete run; for a run stopped because its state
      went non-finite (NaN or inf), ``{"step": k, "flocks": [b, ...]}``: control step
      k (0-based) is the first whose accelerations or states were not all finite, in
      the flocks listed (sorted). Then the arrays hold control steps ``0..k-1`` only
      (K = k, every value finite unless the initial state was not) and ``k`` is less
      than the run's requested steps.
    """

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    pred_pos: np.ndarray
    pred_vel: np.ndarray
    obstacles: np.ndarray
    target: np.ndarray
    dt: float
    eta: int
    nonfinite: dict[str, Any] | None = None

    @property
    def control_steps(self) -> int:
        return self.acc.shape[1]

    def control_pos(self) -> np.ndarray:
        """Positions at control steps k = 0..K: ``(B, K+1, n, d)``."""
        return self.pos[:, :: self.eta]

    def control_vel(self) -> np.ndarray:
        return self.vel[:, :: self.eta]

    def control_pred_pos(self) -> np.ndarray:
        return self.pred_pos[:, :: self.eta]
