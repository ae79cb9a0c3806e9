"""Perturbations between the world and a controller (issue #29, docs/robustness.md).

Two wrappers of the controller protocol, built by :func:`wrap_observation` and
:func:`wrap_command` from a run's ``[perturb]`` section
(:class:`~neuroflock.core.config.PerturbConfig`). Neither touches the true state that
the runner advances and the metrics read: they change only what the controller sees
and what its command does.

:class:`Perturbed` (observation side). Each control step it pushes the true state into
a buffer of the last ``delay + 1`` states and builds the controller's observation from
the state ``delay`` control steps old (the initial state while fewer have passed):

- distributed controllers (DNC of the dnn, lstm and set architectures, Reynolds;
  ``mode = "views"``; a message-passing model is refused: its messages would be
  exchanged inside each view):
  every agent i gets a **local view**, a flock of its own ``V + 1`` agents: itself
  (exact: an agent knows its own state), then its ``V = view`` nearest neighbours by
  the true (delayed) positions, each sensed with its own Gaussian noise (SD
  ``pos_noise``, ``vel_noise``; independent per observer, neighbour and control step)
  and each dropped with probability ``dropout`` (moved out of range, never the agent
  itself). The inner controller runs on all ``B * n`` views and agent i takes the
  command of its own row (row 0 of its view). The predator and the obstacle centres
  are sensed with the same noise and dropout per observer when ``hazards``; the
  target is known exactly. Choosing the V candidates by the true positions is the
  one thing an agent gets for free: the controller picks its own neighbours among
  them by the noisy ones, and V (16) is well above every shipped model's 5-12.
- centralized controllers and the MPCs (CMPC, DMPC; ``mode = "broadcast"``): every
  agent's state reaches the controller as one broadcast, with one noise draw per agent
  and step shared by every reader; a lost broadcast (probability ``dropout``) leaves
  the reader with that agent's last received state.

:class:`Disturbed` (command side): actuation noise (Gaussian, SD ``actuation * amax``
per agent, component and control step) and wind (a uniform field of magnitude
``wind * amax`` per flock, constant, or with its direction drifting with correlation
time ``wind_tau``) are added to the bounded command; the plant applies the sum
(:meth:`disturbance`, read by the runner).

With ``predict`` (:mod:`~neuroflock.controllers.latency`) the delayed observation is
moved on to now: each agent's own state (every state, in a broadcast) rolled through
the plant by the commands issued since, kept in the carry; neighbours and the predator
extrapolated from what was sensed of them. In views mode a prediction gives every agent
a view of its own even without noise (it alone knows its commands).

Randomness is seeded like the initial states: run i of seed s draws from
``fold_in(fold_in(key(perturb.seed), s), i)``, then one key per control step, so a
run's perturbations are the same alone or in a batch.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.controllers.disturbance import Compensated
from neuroflock.controllers.latency import (
    Ahead,
    extrapolate,
    neighbours_now,
    push,
    roll_forward,
)
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState
from neuroflock.plants.point_mass import PointMass
from neuroflock.spatial.neighbors import gather, knn

Params = Any
Carry = Any

FAR = 1.0e4
"""Distance [length] at which a dropped neighbour or predator is placed (per slot, so
no two tie): beyond every sensing radius and every kNN of the real agents."""
CENTRALIZED = ("cmpc", "dmpc")
"""Controllers observed through broadcasts rather than local views (see module doc)."""


@dataclass(frozen=True)
class Perturbation:
    """Static settings of :class:`Perturbed` (hashable: a jit static argument). The
    levels themselves (noise SDs, dropout) are traced params (:func:`sensing_levels`),
    so a sweep over them compiles its loop once."""

    sensing: bool = False
    """Whether observations differ between observers (noise or dropout above 0)."""
    delay: int = 0
    hazards: bool = True
    view: int = 16
    mode: str = "views"
    predict: str = "none"
    """Delay compensation (:mod:`~neuroflock.controllers.latency`); ``none``: today's."""
    plant: PointMass | None = None
    """The plant the observer rolls its own commands through (``predict`` only)."""

    @property
    def depth(self) -> int:
        """States the buffer holds: ``delay + 1``, one more for an acceleration."""
        return self.delay + 1 + (self.predict == "constant_acceleration")

    @property
    def per_observer(self) -> bool:
        """Whether every agent gets a view of its own: noise or dropout, or a prediction
        (each agent rolls itself forward by its own commands, the others by velocity)."""
        return self.sensing or (self.mode == "views" and self.predict != "none")


def sensing_levels(pos_noise: float = 0.0, vel_noise: float = 0.0, dropout: float = 0.0) -> Array:
    """The traced levels of :class:`Perturbed`: ``[pos_noise, vel_noise, dropout]``."""
    return jnp.asarray([pos_noise, vel_noise, dropout], jnp.float32)


def run_keys(base: Array, first_run: Array, batch: int) -> Array:
    """``(B, 2)`` uint32: flock b's key, ``fold_in(base, first_run + b)``."""
    runs = first_run + jnp.arange(batch, dtype=jnp.uint32)
    return jax.vmap(lambda r: jax.random.fold_in(base, r))(runs)


def base_key(seed: int, run_seed: int, salt: int) -> np.ndarray:
    """The raw key of a run config: ``perturb.seed``, the run's ``seed`` and a salt
    that keeps the observation and command streams apart."""
    key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), run_seed), salt)
    return np.asarray(key)


def _far(origin: Array, count: int) -> Array:
    """``(..., count, d)`` points FAR, 2 FAR, ... from ``origin (..., d)`` along axis 0."""
    d = origin.shape[-1]
    step = jnp.zeros((d,), origin.dtype).at[0].set(FAR)
    ranks = jnp.arange(1, count + 1, dtype=origin.dtype)[:, None]
    return origin[..., None, :] + ranks * step


@dataclass(frozen=True)
class Perturbed:
    """The controller ``inner`` fed perturbed observations; see the module docstring.

    Params: ``(inner params, base key (2,) uint32, first run (uint32 scalar), levels
    (3,) float32)`` (:func:`sensing_levels`).
    Carry: ``(inner carry, flock keys (B, 2), step (int32), buffer, held, cmds)``; the
    buffer holds the last ``delay + 1`` true ``(pos, vel, pred_pos, pred_vel)``, newest
    first; ``held`` the broadcast mode's last received ``(pos, vel)``; ``cmds`` the
    last ``delay`` commands issued ``(delay, B, n, d)``, newest first (``()`` without
    ``predict``).
    """

    inner: Any
    p: Perturbation

    @property
    def name(self) -> str:
        return self.inner.name

    def _sensed(self, state: FlockState) -> tuple[Array, ...]:
        return (state.pos, state.vel, state.pred_pos, state.pred_vel)

    def init(self, params: Params, state: FlockState) -> Carry:
        inner_params, base, first, levels = params
        keys = run_keys(base, first, state.batch)
        now = self._sensed(state)
        buf = tuple(jnp.broadcast_to(x, (self.p.depth, *x.shape)) for x in now)
        held = (state.pos, state.vel)
        step = jnp.zeros((), jnp.int32)
        shape = (self.p.delay, *state.pos.shape)
        cmds = () if self.p.predict == "none" else jnp.zeros(shape, state.pos.dtype)
        obs, _ = self._observe(state, (keys, step, cmds), buf, held, levels)
        return (self.inner.init(inner_params, obs), keys, step, buf, held, cmds)

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, keys, k, _, _, cmds = carry
        obs, buf, held = self.observation(params, state, carry)
        acc, inner_carry = self.inner.step(params[0], obs, inner_carry)
        acc = self.own_rows(acc, state)
        if self.p.predict != "none":
            cmds = push(cmds, acc.astype(state.pos.dtype))
        return acc, (inner_carry, keys, k + 1, buf, held, cmds)

    def observation(
        self, params: Params, state: FlockState, carry: Carry
    ) -> tuple[FlockState, tuple, tuple]:
        """What the controller sees this step (a state of ``B`` flocks, or ``B * n``
        local views), with the carry's new buffer and held broadcasts."""
        _, keys, k, buf, held, cmds = carry
        now = self._sensed(state)
        # Newest first: after the push, entry `delay` is the state `delay` steps old
        # (the initial state, repeated, until that many steps have passed).
        buf = tuple(jnp.concatenate([x[None], b[:-1]]) for x, b in zip(now, buf, strict=True))
        obs, held = self._observe(state, (keys, k, cmds), buf, held, params[3])
        return obs, buf, held

    def own_rows(self, per_view: Array, state: FlockState) -> Array:
        """``(B, n, ...)`` from a per-agent output of the observation: each agent's own
        row of its local view (views mode), or the output as it is."""
        if self.p.mode == "views" and self.p.per_observer:
            b, n = state.pos.shape[:2]
            return per_view[:, 0].reshape(b, n, *per_view.shape[2:])
        return per_view

    def _observe(
        self, state: FlockState, clock: tuple, buf: tuple, held: tuple, levels: Array
    ) -> tuple[FlockState, tuple]:
        """``clock``: ``(flock keys, step, cmds)``."""
        keys, k, cmds = clock
        pos, vel, pp, pv = (b[self.p.delay] for b in buf)
        old = state.replace(pos=pos, vel=vel, pred_pos=pp, pred_vel=pv)
        ahead = None
        if self.p.predict != "none":
            older = buf[1][-1] if self.p.depth > self.p.delay + 1 else None
            ahead = Ahead(cmds, jnp.minimum(k, self.p.delay).astype(jnp.int32), older)
        if self.p.mode == "broadcast":
            if self.p.sensing:
                step_keys = jax.vmap(lambda key: jax.random.fold_in(key, k))(keys)
                old, held = _broadcast(self.p, levels, old, step_keys, held)
            return (old if ahead is None else _forward(self.p, old, ahead)), held
        if not self.p.per_observer:
            return old, held
        step_keys = jax.vmap(lambda key: jax.random.fold_in(key, k))(keys)
        return _views(self.p, levels, old, step_keys, ahead), held


def _forward(p: Perturbation, seen: FlockState, ahead: Ahead) -> FlockState:
    """A broadcast moved to now: every agent by the commands the controller issued, the
    predator at its sensed velocity (the reader knows each broadcast's age; one held
    after a loss is moved as if it were ``delay`` old)."""
    pos, vel = roll_forward(p.plant, seen.pos, seen.vel, ahead)
    return seen.replace(
        pos=pos, vel=vel, pred_pos=extrapolate(p.plant, seen.pred_pos, seen.pred_vel, ahead)
    )


def _broadcast(
    p: Perturbation, levels: Array, state: FlockState, keys: Array, held: tuple
) -> tuple[FlockState, tuple]:
    """One noisy broadcast per agent; a lost one leaves the last received state."""
    pos_noise, vel_noise, dropout = levels[0], levels[1], levels[2]
    _, n, d = state.pos.shape

    def draws(key: Array) -> tuple[Array, Array, Array, Array, Array]:
        kp, kv, kd, kpp, kpv = jax.random.split(key, 5)
        return (
            jax.random.normal(kp, (n, d), state.pos.dtype),
            jax.random.normal(kv, (n, d), state.pos.dtype),
            jax.random.uniform(kd, (n,)),
            jax.random.normal(kpp, state.pred_pos.shape[1:], state.pos.dtype),
            jax.random.normal(kpv, state.pred_pos.shape[1:], state.pos.dtype),
        )

    zp, zv, u, zpp, zpv = jax.vmap(draws)(keys)
    pos = state.pos + pos_noise * zp
    vel = state.vel + vel_noise * zv
    lost = (u < dropout)[..., None]
    pos = jnp.where(lost, held[0], pos)
    vel = jnp.where(lost, held[1], vel)
    out = state.replace(pos=pos, vel=vel)
    if p.hazards:
        out = out.replace(
            pred_pos=state.pred_pos + pos_noise * zpp,
            pred_vel=state.pred_vel + vel_noise * zpv,
            obstacles=_noisy_obstacles(state.obstacles, pos_noise * _obstacle_draw(keys, state)),
        )
    return out, (pos, vel)


def _obstacle_draw(keys: Array, state: FlockState, observers: int = 0) -> Array:
    """Standard normal offsets of the obstacle centres ``(B, [observers,] M, 2)``."""
    m = state.obstacles.shape[1]
    shape = (observers, m, 2) if observers else (m, 2)
    return jax.vmap(lambda key: jax.random.normal(jax.random.fold_in(key, 7), shape))(keys)


def _noisy_obstacles(obs: Array, offset: Array) -> Array:
    """Obstacle rows ``(..., M, 6)`` with their centres moved by ``offset (..., M, 2)``
    (padding rows, kind -1, stay as they are)."""
    real = (obs[..., 0] > -0.5)[..., None]
    centre = obs[..., 1:3] + jnp.where(real, offset, 0.0).astype(obs.dtype)
    return jnp.concatenate([obs[..., :1], centre, obs[..., 3:]], axis=-1)


def _views(
    p: Perturbation, levels: Array, state: FlockState, keys: Array, ahead: Ahead | None = None
) -> FlockState:
    """Every agent's local view: ``B * n`` flocks of ``V + 1`` agents, the observer first;
    with ``ahead``, each moved to now (the observer by its commands, the rest by their
    sensed velocity)."""
    pos_noise, vel_noise, dropout = levels[0], levels[1], levels[2]
    b, n, d = state.pos.shape
    v = min(p.view, n - 1)
    own = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None, :, None], (b, n, 1))
    slots = jnp.concatenate([own, knn(state.pos, v).astype(jnp.int32)], axis=-1)
    vp = gather(state.pos, slots)  # (B, n, V+1, d)
    vv = gather(state.vel, slots)
    npred = state.pred_pos.shape[1]
    m = state.obstacles.shape[1]
    dt = state.pos.dtype

    def draws(key: Array) -> tuple[Array, ...]:
        ks = jax.random.split(key, 6)
        return (
            jax.random.normal(ks[0], (n, v, d), dt),
            jax.random.normal(ks[1], (n, v, d), dt),
            jax.random.uniform(ks[2], (n, v)),
            jax.random.normal(ks[3], (n, npred, d), dt),
            jax.random.normal(ks[4], (n, npred, d), dt),
            jax.random.uniform(ks[5], (n, npred + m)),
        )

    zp, zv, u, zpp, zpv, uh = jax.vmap(draws)(keys)
    # The observer's own slot (0) is noise-free (moved to now by a prediction); its
    # neighbours are sensed.
    me_p, me_v = vp[:, :, :1], vv[:, :, :1]
    nb_p = vp[:, :, 1:] + pos_noise * zp
    nb_v = vv[:, :, 1:] + vel_noise * zv
    if ahead is not None:
        now_p, now_v = (x[:, :, None] for x in roll_forward(p.plant, state.pos, state.vel, ahead))
        own = (me_p, me_v, now_p, now_v)
        earlier = None
        if ahead.older_vel is not None:  # sensed a step before, with a draw of its own
            z = jax.vmap(lambda key: jax.random.normal(jax.random.fold_in(key, 11), (n, v, d)))
            earlier = gather(ahead.older_vel, slots)[:, :, 1:] + vel_noise * z(keys).astype(dt)
        seen = (nb_p, nb_v, earlier)
        nb_p, nb_v = neighbours_now(p.predict, p.plant, seen, own, ahead)
        me_p, me_v = now_p, now_v
    drop = (u < dropout)[..., None]
    nb_p = jnp.where(drop, _far(me_p[:, :, 0], v), nb_p)
    nb_v = jnp.where(drop, me_v, nb_v)
    view_pos = jnp.concatenate([me_p, nb_p], axis=2).reshape(b * n, v + 1, d)
    view_vel = jnp.concatenate([me_v, nb_v], axis=2).reshape(b * n, v + 1, d)
    pred_p = jnp.broadcast_to(state.pred_pos[:, None], (b, n, npred, d))
    pred_v = jnp.broadcast_to(state.pred_vel[:, None], (b, n, npred, d))
    obs = jnp.broadcast_to(state.obstacles[:, None], (b, n, *state.obstacles.shape[1:]))
    if p.hazards:
        pred_p = pred_p + pos_noise * zpp
        pred_v = pred_v + vel_noise * zpv
    if ahead is not None:
        pred_p = extrapolate(p.plant, pred_p, pred_v, ahead)
    if p.hazards:
        lost = uh < dropout
        # A predator out of sight is placed behind the observer (-x), FAR per slot.
        behind = 2 * me_p - _far(me_p[:, :, 0], npred)
        pred_p = jnp.where(lost[..., :npred, None], behind, pred_p)
        obs = _noisy_obstacles(obs, pos_noise * _obstacle_draw(keys, state, n))
        gone = lost[..., npred:]
        obs = obs.at[..., 0].set(jnp.where(gone, -1.0, obs[..., 0]))
    return FlockState(
        pos=view_pos,
        vel=view_vel,
        pred_pos=pred_p.reshape(b * n, npred, d),
        pred_vel=pred_v.reshape(b * n, npred, d),
        pred_acc=jnp.zeros((b * n, npred, d), dt),
        obstacles=obs.reshape(b * n, *state.obstacles.shape[1:]),
        target=jnp.repeat(state.target, n, axis=0),
    )


@dataclass(frozen=True)
class Disturbed:
    """``inner``'s command plus actuation noise and wind (see the module docstring).

    Params: ``(inner params, base key, first run, levels (2,) float32)``, the levels
    ``[actuation, wind]`` (fractions of amax: traced, so a sweep compiles once).
    Carry: ``(inner carry, flock keys (B, 2), step, wind direction (B, d),
    disturbance (B, n, d))``; the runner adds :meth:`disturbance` of the new carry to
    the bounded command.
    """

    inner: Any
    wind_tau: float
    amax: float
    control_dt: float

    @property
    def name(self) -> str:
        return self.inner.name

    def init(self, params: Params, state: FlockState) -> Carry:
        inner_params, base, first, _ = params
        keys = run_keys(base, first, state.batch)
        d = state.dim

        def direction(key: Array) -> Array:
            z = jax.random.normal(jax.random.fold_in(key, 2**31 - 1), (d,), state.pos.dtype)
            return z / jnp.maximum(jnp.linalg.norm(z), 1e-12)

        wind_dir = jax.vmap(direction)(keys)
        step = jnp.zeros((), jnp.int32)
        return (
            self.inner.init(inner_params, state),
            keys,
            step,
            wind_dir,
            jnp.zeros_like(state.pos),
        )

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, keys, k, wind_dir, _ = carry
        acc, inner_carry = self.inner.step(params[0], state, inner_carry)
        _, n, d = state.pos.shape

        def draws(key: Array) -> tuple[Array, Array]:
            ka, kw = jax.random.split(jax.random.fold_in(key, k))
            return (
                jax.random.normal(ka, (n, d), state.pos.dtype),
                jax.random.normal(kw, (d,), state.pos.dtype),
            )

        za, zw = jax.vmap(draws)(keys)
        if self.wind_tau > 0:
            # A direction on the sphere drifting by a random walk: after wind_tau time
            # units it has moved by about one radian.
            drift = wind_dir + jnp.sqrt(self.control_dt / self.wind_tau) * zw
            wind_dir = drift / jnp.maximum(jnp.linalg.norm(drift, axis=-1, keepdims=True), 1e-12)
        actuation, wind = params[3][0], params[3][1]
        extra = actuation * self.amax * za + (wind * self.amax) * wind_dir[:, None]
        return acc, (inner_carry, keys, k + 1, wind_dir, extra)

    def disturbance(self, carry: Carry) -> Array:
        """``(B, n, d)`` acceleration the plant adds to the bounded command this step."""
        return carry[4]


def observed_features(controller: Any, params: Params, state: FlockState, carry: Carry) -> Array:
    """The raw features ``(B, n, F)`` a DNC computes this step from what it observes,
    through any :class:`Perturbed` and :class:`Disturbed` around it (DAgger trains on
    them: the learner flies perturbed, the teacher labels the true state)."""
    if isinstance(controller, Disturbed):
        return observed_features(controller.inner, params[0], state, carry[0])
    if isinstance(controller, Compensated):
        return observed_features(controller.inner, params, state, carry[0])
    if isinstance(controller, Perturbed):
        obs, _, _ = controller.observation(params, state, carry)
        return controller.own_rows(controller.inner.features(obs), state)
    return controller.features(state)


def _params(inner_params: Params, cfg: Any, salt: int, levels: Array) -> Params:
    base = base_key(cfg.perturb.seed, cfg.seed, salt)
    first = jnp.asarray(cfg.first_run, jnp.uint32)
    return (inner_params, jnp.asarray(base), first, levels)


def _point_mass(plant: Any) -> PointMass:
    """The point-mass plant of ``cfg.plant`` (its ``dim`` is not read by a roll-forward;
    check_perturb refuses a prediction on another plant)."""
    return PointMass(dt=plant.dt, eta=plant.eta, vmax=plant.vmax, amax=plant.amax)


def wrap_observation(controller: Any, params: Params, cfg: Any) -> tuple[Any, Params]:
    """``controller`` behind :class:`Perturbed` when ``cfg.perturb`` perturbs what it
    senses (noise, delay, dropout); otherwise unchanged (bit-identical runs)."""
    q = cfg.perturb
    sensing = q.pos_noise > 0 or q.vel_noise > 0 or q.dropout > 0
    if not (sensing or q.delay):
        return controller, params
    # Without a delay there is nothing to predict: the run stays today's to the bit.
    predict = str(q.predict) if q.delay else "none"
    p = Perturbation(
        sensing=bool(sensing),
        delay=int(q.delay),
        hazards=bool(q.hazards),
        view=int(q.view),
        mode="broadcast" if cfg.controller in CENTRALIZED else "views",
        predict=predict,
        plant=None if predict == "none" else _point_mass(cfg.plant),
    )
    levels = sensing_levels(q.pos_noise, q.vel_noise, q.dropout)
    exchanges = getattr(controller, "exchanges", False) and p.mode == "views"
    if exchanges and (q.pos_noise > 0 or q.vel_noise > 0 or predict != "none"):
        # A local view is one agent's flock: the messages would be exchanged inside each
        # view (carried states of other views' agents), not between the agents.
        raise ConfigError(
            f"model {cfg.model!r} exchanges messages: sensing noise and predict "
            "(per-agent local views) are not modelled for it yet; dropout (of its "
            "message links), delay, actuation and wind are"
        )
    if exchanges and q.dropout > 0:
        controller, params = LossyLinks(controller), _params(params, cfg, 1, levels)
        if not q.delay:
            return controller, params
        # The delay alone is left to Perturbed: the whole flock seen late, no view.
        p, levels = dataclasses.replace(p, sensing=False), sensing_levels()
    if p.mode == "views" and p.per_observer and hasattr(controller, "rows"):
        # Only the observer's command of each view is used: a DNC (Reynolds) computes that
        # row alone, its kNN within the view, features and network (its neighbours are
        # still the whole view's agents): at 10,000 agents the views' kNN of every row
        # cost more than the rest of the step (benchmarks/perturbed_step.py).
        controller = dataclasses.replace(controller, rows=1)
    return Perturbed(controller, p), _params(params, cfg, 1, levels)


@dataclass(frozen=True)
class LossyLinks:
    """A message-passing controller whose messages are lost: each round, every message
    agent i would receive from a neighbour it senses is lost with probability
    ``dropout`` (independent per link, round, control step; the neighbour's token is
    still sensed: the sensor and the radio are apart). Params as :class:`Perturbed`'s
    (``levels[2]``: the dropout); carry ``(inner carry, flock keys (B, 2), step)``."""

    inner: Any

    @property
    def name(self) -> str:
        return self.inner.name

    @property
    def exchanges(self) -> bool:
        return True

    def init(self, params: Params, state: FlockState) -> Carry:
        inner_params, base, first, _ = params
        keys = run_keys(base, first, state.batch)
        return (self.inner.init(inner_params, state), keys, jnp.zeros((), jnp.int32))

    def step(self, params: Params, state: FlockState, carry: Carry) -> tuple[Array, Carry]:
        inner_carry, keys, k = carry
        spec, n = self.inner.spec, state.agents
        shape = (spec.rounds, n, min(spec.tokens, n - 1))  # (M, n, k): the kNN's slots

        def kept(key: Array) -> Array:
            return jax.random.uniform(jax.random.fold_in(key, k), shape) >= params[3][2]

        links = jnp.moveaxis(jax.vmap(kept)(keys), 0, 1)  # (M, B, n, k)
        acc, inner_carry = self.inner.step(params[0], state, inner_carry, links)
        return acc, (inner_carry, keys, k + 1)


def wrap_command(controller: Any, params: Params, cfg: Any) -> tuple[Any, Params]:
    """``controller`` behind :class:`Disturbed` when ``cfg.perturb`` has actuation noise
    or wind; otherwise unchanged."""
    q = cfg.perturb
    if not (q.actuation > 0 or q.wind > 0):
        return controller, params
    wrapped = Disturbed(
        controller,
        wind_tau=float(q.wind_tau),
        amax=float(cfg.plant.amax),
        control_dt=float(cfg.plant.control_dt),
    )
    levels = jnp.asarray([q.actuation, q.wind], jnp.float32)
    return wrapped, _params(params, cfg, 2, levels)


def unwrap(controller: Any, carry: Carry) -> tuple[Any, Carry]:
    """The controller inside any :class:`Disturbed` and
    :class:`~neuroflock.controllers.disturbance.Compensated`, and its carry (to read,
    e.g., a safety filter's counts)."""
    while isinstance(controller, Disturbed | Compensated):
        controller, carry = controller.inner, carry[0]
    return controller, carry
