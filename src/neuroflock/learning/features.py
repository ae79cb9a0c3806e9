"""Per-agent feature vectors (SPEC section 4): one code path for data and execution.

Every agent sees itself and its N = 5 nearest neighbours (nearest first, ties to
the lower index). Per slot ``s = 0..N`` (slot 0 is the agent itself) the layout is:

- ``basic``/``collision`` (2D: 24 features, 3D: 36): ``[p_s, v_s]`` for every slot;
- ``obstacles`` (38): ``[p_s, v_s, o_s]`` for every slot, then the target ``g``,
  where ``o_s`` is the closest obstacle boundary point of agent s;
- ``predator`` (28): ``[p_s, v_s]`` for every slot, then the predator ``[p_pred, v_pred]``.

Two encodings share this layout:

- ``absolute`` (the paper's): positions as they are;
- ``relative`` (translation invariant): every position (agents', obstacle points,
  target, predator) minus the agent's own position, so slot 0's position is 0.
  Velocities stay absolute.

The same :func:`encode` builds the training data and runs inside the neural
controller at execution time.
"""

from __future__ import annotations

import jax.numpy as jnp

from neuroflock.neighbors import gather, knn
from neuroflock.scenarios import Scenario
from neuroflock.scenarios.obstacles import nearest_obstacle
from neuroflock.state import Array, FlockState

ENCODINGS = ("absolute", "relative")


def feature_size(scenario: Scenario, neighbors: int = 5) -> int:
    """Length F of one agent's feature vector in ``scenario``."""
    d = scenario.dim
    per_slot = 3 * d if scenario.has_obstacles else 2 * d
    extra = (d if scenario.has_target else 0) + (2 * d if scenario.has_predator else 0)
    return (neighbors + 1) * per_slot + extra


def neighbor_slots(pos: Array, neighbors: int) -> Array:
    """Agent indices of every agent's slots ``(B, n, N+1)``: itself first, then neighbours."""
    b, n, _ = pos.shape
    own = jnp.broadcast_to(jnp.arange(n)[None, :, None], (b, n, 1))
    return jnp.concatenate([own, knn(pos, neighbors)], axis=-1)


def encode(
    state: FlockState, scenario: Scenario, encoding: str = "relative", neighbors: int = 5
) -> Array:
    """Feature vectors of every agent of every flock.

    Args:
      state: flock state with positions ``(B, n, d)``.
      scenario: decides which blocks exist (obstacles, target, predator).
      encoding: ``absolute`` or ``relative``.
      neighbors: N, the neighbourhood size.
    Returns:
      ``(B, n, F)`` with F = :func:`feature_size`.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    pos, vel = state.pos, state.vel
    b, n, d = pos.shape
    slots = neighbor_slots(pos, neighbors)  # (B, n, S)
    origin = pos[:, :, None, :] if encoding == "relative" else jnp.zeros_like(pos)[:, :, None]
    blocks = [gather(pos, slots) - origin, gather(vel, slots)]
    if scenario.has_obstacles:
        _, point = nearest_obstacle(pos, state.obstacles)  # (B, n, 2)
        blocks.append(gather(point, slots) - origin)
    per_slot = jnp.concatenate(blocks, axis=-1).reshape(b, n, -1)
    extra = []
    if scenario.has_target:
        extra.append(state.target[:, None, :] - origin[:, :, 0])
    if scenario.has_predator:
        extra.append(state.pred_pos[:, :1] - origin[:, :, 0])
        extra.append(jnp.broadcast_to(state.pred_vel[:, :1], (b, n, d)))
    if not extra:
        return per_slot
    extra = [jnp.broadcast_to(e, (b, n, e.shape[-1])) for e in extra]
    return jnp.concatenate([per_slot, *extra], axis=-1)
