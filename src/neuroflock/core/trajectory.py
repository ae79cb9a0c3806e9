"""Closed-loop trajectories as NumPy arrays (what the runner returns and files hold)."""

from __future__ import annotations

import dataclasses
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
    - ``time_steps``: ``None`` when every time step is kept (the default and the
      paper's record); else the ``(T,)`` increasing time-step indices of the states
      held, 0 first and the last time step ``K * eta`` last (a run recorded every k-th
      time step, or its initial and final states only: see
      :class:`~neuroflock.core.config.RecordConfig`). Then ``pos`` and friends are
      ``(B, T, ., d)`` and ``acc`` holds the control steps whose first time step is
      kept, final step excluded (:meth:`acc_steps`).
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
    time_steps: np.ndarray | None = None

    @property
    def control_steps(self) -> int:
        """K, the control steps the run flew (whatever the record kept)."""
        if self.time_steps is None:
            return self.acc.shape[1]
        return int(self.time_steps[-1]) // self.eta

    def steps(self) -> np.ndarray:
        """``(T,)`` time-step index of every state held (``0..K*eta`` when all are)."""
        if self.time_steps is None:
            return np.arange(self.pos.shape[1])
        return self.time_steps

    def acc_steps(self) -> np.ndarray:
        """The control steps whose accelerations :attr:`acc` holds, in order."""
        if self.time_steps is None:
            return np.arange(self.acc.shape[1])
        t = self.time_steps
        return t[(t % self.eta == 0) & (t < t[-1])] // self.eta

    def _control_index(self) -> slice | np.ndarray:
        if self.time_steps is None:
            return slice(None, None, self.eta)
        idx = np.flatnonzero(self.time_steps % self.eta == 0)
        if len(idx) != self.control_steps + 1:
            raise ValueError(
                f"this trajectory holds {len(idx)} of its {self.control_steps + 1} control-step"
                " states (it was recorded thinned): the metrics need every one"
            )
        return idx

    def control_pos(self) -> np.ndarray:
        """Positions at control steps k = 0..K: ``(B, K+1, n, d)``."""
        return self.pos[:, self._control_index()]

    def control_vel(self) -> np.ndarray:
        return self.vel[:, self._control_index()]

    def control_pred_pos(self) -> np.ndarray:
        return self.pred_pos[:, self._control_index()]

    def thinned(self, every: int, final_only: bool = False) -> Trajectory:
        """The states a record keeps: time steps that are multiples of ``every`` and the
        last one, or (``final_only``) the initial and the last; accelerations at the
        control steps whose first time step is kept."""
        t = self.steps()
        last = t[-1]
        mask = (t == 0) | (t == last) if final_only else (t % every == 0) | (t == last)
        if mask.all():
            return self
        kept = t[mask]
        starts = kept[(kept % self.eta == 0) & (kept < last)] // self.eta
        acc_keep = np.isin(self.acc_steps(), starts)
        return dataclasses.replace(
            self,
            pos=self.pos[:, mask],
            vel=self.vel[:, mask],
            acc=self.acc[:, acc_keep],
            pred_pos=self.pred_pos[:, mask],
            pred_vel=self.pred_vel[:, mask],
            time_steps=kept,
        )
