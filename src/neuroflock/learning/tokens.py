"""Neighbourhood token features of the ``set`` controller (beyond the paper, issue #27).

Every agent i sees the set of its neighbours within the sensing radius ``radius``, with
its :data:`TOKEN_FLOOR` nearest always in (an isolated agent still sees someone, as
the DMPC's neighbourhood of SPEC), capped at its ``K`` nearest. Each neighbour j is a
token of ``1 + 2 d`` values::

    [mask, p_j - p_i, v_j - v_i]

(mask 1 for a neighbour in view; padding tokens, beyond the view or beyond the flock's
``n - 1`` others, are all zeros). The tokens are ordered nearest first only because the
kNN returns them so: the network pools them permutation-invariantly and never reads
their order. Then, for each world element with tokens of its own type
(``WorldElement.token_block``: the obstacles, the predator), ``token_count`` tokens of
the same layout, ``[mask, q - p_i, u - v_i]`` for the closest point q and velocity u of
each of the element's nearest parts within the radius (an obstacle is still, so its
relative velocity is ``-v_i``; the predator is always in view); a world of any number
of obstacles fills its :data:`HAZARD_TOKENS` with the nearest four. After the tokens
comes the agent's context::

    [v_i, count / K, own world features..., flock world features...]

where ``count`` is the number of tokens in view (a mean pool cannot count), the own
world features are the scenario's per-agent blocks of agent i alone (the obstacles
scenario's closest obstacle point, relative to p_i) and the flock features its
flock-wide blocks (the target, the predator's position relative to p_i and its
velocity). Positions are relative throughout (translation invariance); the own
velocity stays absolute (the speed bound vmax acts on it).

The flat layout ``(..., K (1 + 2 d) + C)`` lets tokens travel through the data, DAgger
and the controller as the slot features do; :class:`neuroflock.learning.models.SetNet`
unflattens them. Units are the state's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.state import Array, FlockState
from neuroflock.learning.modelio import Normalizer
from neuroflock.scenarios import Scenario
from neuroflock.spatial.neighbors import gather, knn

TOKEN_FLOOR = 5
"""Nearest neighbours always in view, whatever their distance (the paper's N)."""
DEFAULT_TOKENS = 16
"""Default cap K on the neighbour tokens."""
DEFAULT_RADIUS = 10.0
"""Default sensing radius [length]."""
HAZARD_TOKENS = 4
"""Obstacle tokens (``Obstacles.token_count``): an agent's nearest four obstacles."""


def hazard_tokens(scenario: Scenario) -> int:
    """World tokens after the neighbours' in ``scenario``'s layout (0: none)."""
    return sum(e.token_count for e in scenario.elements if e.token_block)


def token_size(dim: int) -> int:
    """Values per neighbour token in ``dim`` dimensions: mask, position, velocity."""
    return 1 + 2 * dim


def token_names(scenario: Scenario, tokens: int) -> list[str]:
    """A name per value of the flat layout: ``t0.m``, ``t0.px``, ..., ``s0.vx``, ``count``,
    then the world blocks (``s0.ox``: the agent's closest obstacle point; ``g.x``,
    ``pred.px``, ``pred.vx``), named as in the slot features so hazard weighting reads them.
    """
    axes = "xyz"[: scenario.dim]
    names = [
        f"t{t}.{b}" for t in range(tokens) for b in ["m", *(f"{q}{a}" for q in "pv" for a in axes)]
    ]
    for e in scenario.elements:
        if e.token_block:
            names += [
                f"{e.token_block}{t}.{b}"
                for t in range(e.token_count)
                for b in ["m", *(f"{q}{a}" for q in "pv" for a in axes)]
            ]
    names += [f"s0.v{a}" for a in axes] + ["count"]
    for e in scenario.elements:
        names += [f"s0.{b}{a}" for b in e.slot_blocks for a in axes]
    for e in scenario.elements:
        for b in e.flock_blocks:
            names += [f"{b}{a}" if "." in b else f"{b}.{a}" for a in axes]
    return names


def encode_tokens(
    state: FlockState,
    scenario: Scenario,
    tokens: int,
    radius: float,
    rows: int = 0,
    neighbours: Array | None = None,
) -> Array:
    """Token features of every agent of every flock (see the module docstring).

    Args:
      state: positions and velocities ``(B, n, d)`` (n >= 2), world elements as read
        by :func:`neuroflock.learning.features.encode`.
      tokens: K, the most neighbour tokens (``n - 1`` fewer: the rest is padding).
      radius: sensing radius [length]; the :data:`TOKEN_FLOOR` nearest are in view
        beyond it.
      rows: the features of each flock's first ``rows`` agents only (0: all), the same
        values (their neighbours are still all ``n`` agents).
      neighbours: the kNN ``(B, q, min(K, n - 1))`` int32 of these positions, when
        the caller has it already (the message model's rounds reuse it); None:
        computed here.
    Returns:
      ``(B, n, K (1 + 2 d) + C)`` (``(B, rows, ...)``) in the dtype of ``state.pos``.
    """
    pos, vel = state.pos, state.vel
    b, n, d = pos.shape
    if d != scenario.dim:
        raise ValueError(f"state has dimension {d}, scenario {scenario.name!r} has {scenario.dim}")
    if n < 2 or tokens < 1:
        raise ValueError(f"token features need 2 agents and 1 token, got {n} and {tokens}")
    k = min(tokens, n - 1)
    q = min(rows, n) if rows else n
    idx = knn(pos, k, q).astype(jnp.int32) if neighbours is None else neighbours  # nearest first
    # Neighbours are gathered from every agent; the observers are the first q.
    every_p, every_v, pos, vel = pos, vel, pos[:, :q], vel[:, :q]
    rel_p = gather(every_p, idx) - pos[:, :, None, :]
    rel_v = gather(every_v, idx) - vel[:, :, None, :]
    dist2 = jnp.sum(rel_p * rel_p, axis=-1)
    rank = jnp.arange(k)[None, None, :]
    mask = ((rank < TOKEN_FLOOR) | (dist2 <= radius * radius)).astype(pos.dtype)
    tok = jnp.concatenate([mask[..., None], rel_p, rel_v], axis=-1) * mask[..., None]
    if k < tokens:
        tok = jnp.pad(tok, ((0, 0), (0, 0), (0, tokens - k), (0, 0)))
    parts = [tok.reshape(b, q, -1)]
    for e in scenario.elements:
        if e.token_block:
            dist, point, part_vel = e.token_points(state)
            seen = (dist[:, :q], point[:, :q], part_vel)
            tok_e = _part_tokens(seen, pos, vel, radius, e.token_count)
            parts.append(tok_e.reshape(b, q, -1))
    parts += [vel, jnp.sum(mask, axis=-1, keepdims=True) / tokens]
    for e in scenario.elements:
        for value, is_position in e.slot_features(state):
            parts.append(value[:, :q] - pos if is_position else value[:, :q])
    for e in scenario.elements:
        for value, is_position in e.flock_features(state):
            v = value - pos if is_position else jnp.broadcast_to(value, (b, q, d))
            parts.append(v)
    return jnp.concatenate([p.astype(pos.dtype) for p in parts], axis=-1)


def _part_tokens(
    parts: tuple[Array, Array, Array], pos: Array, vel: Array, radius: float, count: int
) -> Array:
    """``(B, n, count, 1 + 2 d)`` tokens ``[mask, q - p_i, u - v_i]`` of an element's
    nearest ``count`` parts in view from ``WorldElement.token_points`` (a padding part
    lies beyond every radius)."""
    dist, point, part_vel = parts
    b, n, m = dist.shape
    h = min(count, m)
    if h == 0:
        return jnp.zeros((b, n, count, 1 + 2 * vel.shape[-1]), vel.dtype)
    neg, idx = jax.lax.top_k(-dist, h)  # nearest first
    near = jnp.take_along_axis(point, idx[..., None], axis=2)
    rel_p = near - pos[:, :, None]
    rel_v = gather(part_vel, idx) - vel[:, :, None]
    mask = (-neg <= radius).astype(vel.dtype)
    tok = jnp.concatenate([mask[..., None], rel_p, rel_v], axis=-1) * mask[..., None]
    return jnp.pad(tok, ((0, 0), (0, 0), (0, count - h), (0, 0)))


def fit_token_normalizer(
    x: np.ndarray,
    tokens: int,
    dim: int,
    floor: float,
    isotropic: bool = False,
    hazards: int = 0,
) -> Normalizer:
    """Input normaliser of token features ``x (..., F)`` that keeps the set symmetric.

    Every token slot gets the same mean and std per value (fitted over the tokens in
    view only, so padding does not pull them), and the mask is left as it is (mean 0,
    std 1: it stays exactly 0 or 1 for the pools). The context is normalised per value.
    ``isotropic`` (the ``geo`` phi): positions and velocities keep mean 0 and take one
    scale each (the RMS over the axes), so a normalised token is the relative position
    and velocity in new units, and its distance and radial speed are true ones scaled.
    ``hazards``: the world tokens after the ``tokens`` neighbour tokens, normalised
    the same way as a group of their own.
    """
    t = token_size(dim)
    flat = np.asarray(x, np.float32).reshape(-1, x.shape[-1])
    end = (tokens + hazards) * t
    groups = [_slot_stats(flat[:, : tokens * t], tokens, t, dim, floor, isotropic)]
    if hazards:
        groups.append(_slot_stats(flat[:, tokens * t : end], hazards, t, dim, floor, isotropic))
    ctx = Normalizer.fit(flat[:, end:], floor)
    mean = np.concatenate([*(np.tile(m, c) for m, _, c in groups), ctx.mean])
    std = np.concatenate([*(np.tile(v, c) for _, v, c in groups), ctx.std])
    return Normalizer(mean.astype(np.float32), std.astype(np.float32), float(floor))


def _slot_stats(
    block: np.ndarray, count: int, t: int, dim: int, floor: float, isotropic: bool
) -> tuple[np.ndarray, np.ndarray, int]:
    """One token's mean and std ``(t,)`` over the tokens in view of ``block``."""
    tok = block.reshape(-1, t)
    seen = tok[tok[:, 0] > 0.5]
    if seen.shape[0]:
        t_mean = seen.mean(axis=0, dtype=np.float64)
        t_std = np.sqrt(np.maximum(seen.var(axis=0, dtype=np.float64), 0.0))
    else:
        t_mean, t_std = np.zeros(t), np.ones(t)
    if isotropic and seen.shape[0]:
        for lo in (1, 1 + dim):
            part = seen[:, lo : lo + dim].astype(np.float64)
            t_mean[lo : lo + dim] = 0.0
            t_std[lo : lo + dim] = np.sqrt(np.mean(part * part))
    t_mean[0], t_std[0] = 0.0, 1.0
    t_std = np.maximum(t_std, floor)
    t_std[0] = 1.0
    return t_mean, t_std, count
