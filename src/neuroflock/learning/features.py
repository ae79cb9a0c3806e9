"""Per-agent feature vectors (SPEC section 4): one code path for data and execution.

Every agent sees itself and its N = 5 nearest neighbours (nearest first, ties to
the lower index). Per slot ``s = 0..N`` (slot 0 is the agent itself, never its
nearest neighbour: the authors' ``DNC.py`` got that wrong) the layout is:

- ``basic``/``collision`` (2D: 24 features, 3D: 36): ``[p_s, v_s]`` for every slot;
- ``obstacles`` (38): ``[p_s, v_s, o_s]`` for every slot, then the target ``g``,
  where ``o_s`` is the closest obstacle boundary point of agent s (agent s's own
  position when it has no obstacle, e.g. a layout of padding rows only);
- ``predator`` (28): ``[p_s, v_s]`` for every slot, then the predator ``[p_pred, v_pred]``.

Two encodings share this layout:

- ``absolute`` (the paper's): positions as they are;
- ``relative`` (translation invariant): every position (agents', obstacle points,
  target, predator) minus the agent's own position, so slot 0's position is 0.
  Velocities stay absolute.

A third encoding, ``tokens``, is not a slot layout: it is the neighbourhood set of the
``set`` controller (:mod:`neuroflock.learning.tokens`; ``neighbors`` is then its token
cap K and ``radius`` its sensing radius). It goes through the same functions.

The same :func:`encode` builds the training data (through :func:`encode_trajectory`,
which maps it over control steps) and runs inside the neural controller at execution
time. Units are the state's: positions in length, velocities in length / time.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.state import Array, FlockState
from neuroflock.learning import tokens as _tokens
from neuroflock.scenarios import Scenario
from neuroflock.spatial.neighbors import gather, knn

ENCODINGS = ("absolute", "relative", "tokens")
SLOT_ENCODINGS = ("absolute", "relative")
"""The paper's slot layouts (``tokens`` is the set controller's)."""
DEFAULT_NEIGHBORS = 5
"""Neighbourhood size N of the paper (SPEC section 4)."""


def feature_size(
    scenario: Scenario, neighbors: int = DEFAULT_NEIGHBORS, encoding: str = "relative"
) -> int:
    """Length F of one agent's feature vector in ``scenario``."""
    return len(feature_names(scenario, neighbors, encoding))


def feature_names(
    scenario: Scenario, neighbors: int = DEFAULT_NEIGHBORS, encoding: str = "relative"
) -> list[str]:
    """A name per feature, in layout order: ``s0.px``, ``s0.vx``, ..., ``g.x``, ``pred.vx``.

    Slot ``s0`` is the agent itself, ``s1`` its nearest neighbour; the scenario's world
    elements add their blocks (``o`` the closest obstacle point per slot, ``g`` the
    target, ``pred`` the predator). ``tokens``: :func:`neuroflock.learning.tokens.token_names`.
    """
    if encoding == "tokens":
        return _tokens.token_names(scenario, neighbors)
    axes = "xyz"[: scenario.dim]
    blocks = ["p", "v"] + [b for e in scenario.elements for b in e.slot_blocks]
    names = [f"s{s}.{b}{a}" for s in range(neighbors + 1) for b in blocks for a in axes]
    for e in scenario.elements:
        for b in e.flock_blocks:
            names += [f"{b}{a}" if "." in b else f"{b}.{a}" for a in axes]
    return names


def neighbor_slots(pos: Array, neighbors: int, idx: Array | None = None, rows: int = 0) -> Array:
    """Agent indices of every agent's slots ``(B, n, N+1)``: itself first, then neighbours.

    ``pos``: ``(B, n, d)``; neighbours are nearest first, equidistant ones by lower index.
    ``idx (B, n, K)``, ``K >= N``: the flock's kNN when the caller has it already (the
    safety filter computes one for both); its first N slots are ``knn(pos, N)``.
    ``rows``: the slots of each flock's first ``rows`` agents only, ``(B, rows, N+1)``.
    """
    b, n, _ = pos.shape
    q = min(rows, n) if rows else n
    own = jnp.broadcast_to(jnp.arange(q, dtype=jnp.int32)[None, :, None], (b, q, 1))
    near = knn(pos, neighbors, q) if idx is None else idx[:, :q, :neighbors]
    return jnp.concatenate([own, near.astype(jnp.int32)], axis=-1)


def encode(
    state: FlockState,
    scenario: Scenario,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
    radius: float = _tokens.DEFAULT_RADIUS,
    idx: Array | None = None,
    rows: int = 0,
) -> Array:
    """Feature vectors of every agent of every flock.

    Args:
      state: flock state with positions ``(B, n, d)``; the predator (``(B, P, d)``,
        P = 1), obstacles ``(B, M, 6)`` and target ``(B, d)`` are read when the
        scenario has them (``pred_acc`` is never read).
      scenario: its world elements add their blocks (obstacles, target, predator).
      encoding: ``absolute``, ``relative`` or ``tokens``.
      neighbors: N, the neighbourhood size (``1 <= N <= n - 1``); ``tokens``: the cap K.
      radius: the sensing radius of ``tokens`` (unused by the slot encodings).
      idx: ``(B, n, K)`` kNN indices with ``K >= N`` (:func:`neighbor_slots`), or None
        to compute them; unused by ``tokens``.
      rows: the features of each flock's first ``rows`` agents only (0: all), the same
        values as ``encode(...)[:, :rows]`` (a local view's observer: ``DNC.rows``).
    Returns:
      ``(B, n, F)`` (``(B, rows, F)``) with F = :func:`feature_size`, in the dtype of
      ``state.pos``.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    if encoding == "tokens":
        return _tokens.encode_tokens(state, scenario, neighbors, radius, rows)
    pos, vel = state.pos, state.vel
    b, _, d = pos.shape
    if d != scenario.dim:
        raise ValueError(f"state has dimension {d}, scenario {scenario.name!r} has {scenario.dim}")
    slots = neighbor_slots(pos, neighbors, idx, rows)  # (B, q, S)
    q = slots.shape[1]
    # (B, q, 1, d): every agent's own position, or the origin for the paper's encoding
    origin = pos[:, :q, None, :] if encoding == "relative" else jnp.zeros((b, q, 1, d), pos.dtype)
    blocks = [gather(pos, slots) - origin, gather(vel, slots)]
    for element in scenario.elements:
        for value, is_position in element.slot_features(state):
            blocks.append(gather(value, slots) - origin if is_position else gather(value, slots))
    per_slot = jnp.concatenate(blocks, axis=-1).reshape(b, q, -1)
    extra = [
        value - origin[:, :, 0] if is_position else value
        for element in scenario.elements
        for value, is_position in element.flock_features(state)
    ]
    if not extra:
        return per_slot
    extra = [jnp.broadcast_to(e, (b, q, e.shape[-1])).astype(pos.dtype) for e in extra]
    return jnp.concatenate([per_slot, *extra], axis=-1)


class ControlSteps(NamedTuple):
    """Stored runs at the start of their control steps, what :func:`encode_trajectory`
    encodes: ``pos``, ``vel`` ``(B, K, n, d)`` the agents, ``pred_pos``, ``pred_vel``
    ``(B, K, P, d)`` the predator, ``obstacles`` ``(B, M, 6)`` and ``target`` ``(B, d)``
    (constant over a run)."""

    pos: Array
    vel: Array
    pred_pos: Array
    pred_vel: Array
    obstacles: Array
    target: Array


@partial(jax.jit, static_argnames=("scenario", "encoding", "neighbors", "radius"))
def encode_trajectory(
    runs: ControlSteps,
    *,
    scenario: Scenario,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
    radius: float = _tokens.DEFAULT_RADIUS,
) -> Array:
    """Features of every agent at every stored control step, in one jitted call.

    Rebuilds the :class:`FlockState` of each control step from the stored ``runs`` and
    maps :func:`encode` over the steps (``jax.vmap``), so data generation and the
    neural controller share one encoder.

    Returns:
      ``(B, K, n, F)``.
    """

    def at_step(p: Array, v: Array, pp: Array, pv: Array) -> Array:
        state = FlockState(
            pos=p,
            vel=v,
            pred_pos=pp,
            pred_vel=pv,
            pred_acc=jnp.zeros_like(pp),
            obstacles=runs.obstacles,
            target=runs.target,
        )
        return encode(state, scenario, encoding, neighbors, radius)

    return jax.vmap(at_step, in_axes=1, out_axes=1)(
        runs.pos, runs.vel, runs.pred_pos, runs.pred_vel
    )


def hazard_distance(
    features: np.ndarray,
    scenario: Scenario,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
) -> np.ndarray | None:
    """Every sample's distance to its nearest hazard, read from its feature vector.

    A world element names the feature block of its hazard (``WorldElement.hazard``:
    the agent's closest obstacle point ``s0.o``, the predator ``pred.p``); the distance
    is that point's offset from the agent itself (under ``absolute`` encoding minus the
    agent's position ``s0.p``), the smallest over the scenario's hazards.

    Args:
      features: ``(..., F)`` raw (not normalised) features of ``scenario``'s layout.
    Returns:
      ``(...)`` distances in length units (float32), or None when the scenario has no
      hazard.
    """
    blocks = [e.hazard for e in scenario.elements if e.hazard]
    distance = _block_distance(features, scenario, encoding, neighbors)
    if not blocks:
        return None
    dist = None
    for block in blocks:
        d = distance(block)
        dist = d if dist is None else np.minimum(dist, d)
    return dist


def neighbour_distance(
    features: np.ndarray,
    scenario: Scenario,
    encoding: str = "relative",
    neighbors: int = DEFAULT_NEIGHBORS,
) -> np.ndarray:
    """Every sample's distance to its nearest neighbour, read from its feature vector.

    The slot layouts hold the neighbours nearest first (slot 1, ``s1.p``; minus the
    agent's own ``s0.p`` under ``absolute`` encoding), the token layout likewise (token
    0, always in view: ``tokens.TOKEN_FLOOR``).

    Args:
      features: ``(..., F)`` raw (not normalised) features of ``scenario``'s layout.
    Returns:
      ``(...)`` distances in length units (float32).
    """
    distance = _block_distance(features, scenario, encoding, neighbors)
    return distance("t0.p" if encoding == "tokens" else "s1.p")


def _block_distance(
    features: np.ndarray, scenario: Scenario, encoding: str, neighbors: int
) -> Callable[[str], np.ndarray]:
    """``distance(block) (...)``: the length of the position block ``block`` (``s0.o``,
    ``pred.p``, ``s1.p``) of ``features (..., F)`` as an offset from the agent (under
    ``absolute`` encoding minus its own ``s0.p``). ValueError now if ``features`` is not
    ``scenario``'s layout."""
    names = feature_names(scenario, neighbors, encoding)
    if features.shape[-1] != len(names):
        raise ValueError(
            f"features have {features.shape[-1]} values; {scenario.name!r} with "
            f"{neighbors} neighbours has {len(names)}"
        )
    axes = "xyz"[: scenario.dim]

    def distance(block: str) -> np.ndarray:
        offset = features[..., [names.index(f"{block}{a}") for a in axes]]
        if encoding == "absolute":
            offset = offset - features[..., [names.index(f"s0.p{a}") for a in axes]]
        return np.sqrt(np.sum(np.square(offset, dtype=np.float32), axis=-1))

    return distance
