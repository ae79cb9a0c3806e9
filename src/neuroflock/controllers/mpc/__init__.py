r"""Centralized and distributed MPC (paper Sec. II-A, Eq. 5-8, 10; SPEC section 3).

**CMPC** optimises all agents' acceleration sequences of each flock jointly against the
flock-wide objective (the sum of the scenario's cost terms, :mod:`neuroflock.costs`),
predicting the agents with the
point-mass model and the predator with its known pursuit rule (or constant velocity).
**DMPC** gives every agent its own problem over its own sequence and its N nearest
neighbours, predicted at zero acceleration (constant velocity), and the predator by
the same pursuit rule chasing the centroid the agent senses; all agents' problems of
all flocks are solved at once.

.. math::
    \min_{|a(k+t|k)| \le \bar a} \sum_{t=1}^{T} J(p(k+t \mid k))
        + \lambda \sum_{t=0}^{T-1} \|a(k+t \mid k)\|^2

Both solve by projected gradient descent (:mod:`neuroflock.controllers.solver`),
warm-started from the previous solution shifted by one control step (the last step
repeated).

Implementation (why it is fast):

- positions, velocities and accelerations are stored as one plane per spatial
  component (``x`` and ``y`` arrays of shape ``(T, B, n)``, not ``(T, B, n, 2)``
  pairs), so every pairwise quantity is a dense ``(T, B, n, n)`` array vectorised
  along agents; in large flocks (:data:`SPARSE_FROM` agents on) CMPC's pair terms run
  over ``(T, B, n, K)`` neighbour lists instead, built once per control step
  (:mod:`neuroflock.costs.pairs`: every pair any admissible plan can bring within the
  terms' cutoff), and a step whose lists overflow runs on the dense arrays;
- the prediction is a ``lax.scan`` over the T control steps with the eta time steps
  unrolled inside (XLA on CPU compiles an unrolled, stacked horizon several times
  slower);
- the gradient is derived by hand: the stage costs' analytic gradients, then a reverse
  sweep through the bounded double integrator (and, for CMPC's pursuing predator,
  through its rule); pair-term gradients are summed into one weight matrix ``w`` and
  applied as ``p_i sum_j w_ij - (w p)_i`` (a matrix-vector product, cheaper for XLA on
  CPU than reducing ``w_ij (p_i - p_j)`` over ``j``, and insensitive to its YNNPACK
  fusions). ``jax.grad`` of the reference objective
  (the cost terms of :mod:`neuroflock.costs`) is the test oracle (``tests/test_mpc.py``) and
  the ``gradient = "autodiff"`` option.

The decision variable ``x`` of both controllers is ``(T, d, B, n)``: control step,
component, flock, agent (the horizon leads: it is scanned over). CMPC has one problem
per flock (costs ``(B,)``); DMPC one per agent (costs ``(B, n)``). The prediction omits
the plant's acceleration bound: the solver keeps every acceleration inside the amax
ball, where the bound is the identity.

The open choices (r, separation in J2-J4, penalty form, solver rule, step, decay,
iterations) are calibrated in closed loop; the values and one-line reasons are in the
field docstrings of :class:`neuroflock.core.config.MPCConfig`, the measurements in
``docs/mpc.md``.
"""

from neuroflock.controllers.mpc.cmpc import CMPC, make_cmpc
from neuroflock.controllers.mpc.dmpc import DMPC, make_dmpc
from neuroflock.controllers.mpc.objective import (
    GRADIENTS,
    PAIR_MODES,
    PAIR_SLOTS,
    SPARSE_FROM,
    Context,
    MPCCarry,
    cost_weights,
)
from neuroflock.controllers.mpc.predator import pursuit
from neuroflock.controllers.mpc.rollout import rollback, rollout, warm_start

__all__ = [
    "CMPC",
    "DMPC",
    "GRADIENTS",
    "PAIR_MODES",
    "PAIR_SLOTS",
    "SPARSE_FROM",
    "Context",
    "MPCCarry",
    "cost_weights",
    "make_cmpc",
    "make_dmpc",
    "pursuit",
    "rollback",
    "rollout",
    "warm_start",
]
