"""Quadrotor plant (paper Eq. 11-12, Table IV) flown by a cascaded PID, in 3D.

Model
-----
State per agent, in the paper's order, ``x = [x xd y yd z zd phi phid theta thetad psi
psid]`` (m, m/s, rad, rad/s); inputs ``u = [u1 u2 u3 u4]`` (thrust N, torques N m).
Eq. 11 is integrated with classical RK4 at the inner step ``h = dt / substeps``
(default 0.01 s), the inputs held over each inner step. Eq. 12 maps the squared rotor
speeds ``w_i = Omega_i^2`` to the inputs::

    u1 = b (w1 + w2 + w3 + w4)    u2 = L b (w4 - w2)
    u3 = L b (w3 - w1)            u4 = d (-w1 + w2 - w3 + w4)

The PID's inputs are inverted to ``w_i`` and brought into ``[0, omega_max^2]`` (rotors
cannot push down nor spin faster than ``omega_max`` = 320 rad/s: maximum thrust
``4 b omega_max^2`` = 12.8 N = 2.01 x the hover thrust m g = 6.38 N; hover speed 225.7
rad/s): the collective part is clamped, the torque part scaled down until every rotor
fits (:func:`rotor_speeds`), and the resulting speeds give the inputs actually applied.
The gyroscopic term uses the signed rotor speed ``Omega_r = Omega_2 + Omega_4 - Omega_1 - Omega_3``
(rotors 2 and 4 spin against 1 and 3, the sign pattern of ``u4``); the paper prints
``Omega_1 + ... + Omega_4``, which has no net angular momentum meaning, and is
available as ``omega_r = "sum"``. Eq. 11 takes the Euler-angle rates as body rates
(the usual near-hover simplification); we keep it as printed.

Cascaded PID (SPEC section 1; the authors' is not public)
---------------------------------------------------------
Outer loop, at every inner step: the commanded acceleration ``a`` (from CMPC, DNC,
Reynolds; bounded by amax by the runner) drives a *reference point mass*
``v_ref' = a, p_ref' = v_ref`` with ``|v_ref| <= vmax`` (exact integration within a
step; the feed-forward is the reference's own acceleration, so it drops to 0 when the
reference sits at vmax). The desired acceleration is

    a_des = a_ff + vel_p (v_ref - v) + vel_i (p_ref - p)

(a PI on the velocity error; its D term would be the acceleration error, which the
feed-forward already covers). Anti-windup keeps the reference within ``vel_err_max``
and ``pos_err_max`` of the quadrotor. With gravity: ``f = a_des + g e_z``, the
vertical part floored at ``min_lift * g``, the horizontal part shortened so the tilt
is at most ``tilt_max`` (30 deg); then, with the current yaw psi,
``theta_d = atan2(fx cos psi + fy sin psi, fz)``,
``phi_d = atan2((fx sin psi - fy cos psi) cos theta_d, fz)`` and the thrust
``u1 = m fz / (cos phi cos theta)`` at the *current* attitude, so the vertical
acceleration is right even while tilting. Inner loop: attitude PID per axis,
``u2 = Ixx (att_p e_phi + att_i int e_phi - att_d phid)`` (likewise pitch; yaw held at
0 with ``yaw_*``), the derivative acting on the measured rate (no derivative kick when
the set point jumps), the integrals clamped at ``int_max``. The controller's memory
(attitude integrals, reference point mass) lives in :class:`QuadState`; it needs no
previous error because the rates are measured.

The quadrotor's velocity is *not* clipped to vmax: it is a rigid body, not a point
mass. The outer-loop controller respects vmax through its commands, and the reference
point mass it tracks is bounded by vmax, so the speed exceeds vmax only by the
tracking error.

Tuned step response (``python benchmarks/pid_step.py``; default gains, h = 0.01 s,
float32, from hover; acceleration = finite difference of the velocity)::

    step                 rise 90%   overshoot   settle 5%   max |roll|,|pitch|   rotors
    1 m/s^2 along x       0.115 s     11.9 %     0.705 s        6.51 deg        134-290 rad/s
    1 m/s^2 along y       0.115 s     11.9 %     0.705 s        6.51 deg        134-290 rad/s
    1 m/s^2 along z       0.005 s      0.0 %     0.000 s        0.00 deg        237 rad/s
    10 m/s^2 along x     (tilt-limited)                        30.09 deg        0-320 rad/s

The overshoot is the outer loop recovering the velocity lost while the attitude
turns (without it, ``vel_p = vel_i = 0``: no overshoot, but the lag accumulates into
a position offset); the vertical step is immediate because thrust acts at once (rotor
dynamics are not modelled). The runner bounds commands by amax = 1.5 m/s^2 (tilt 8.7
deg), far from the 30 deg limit, which a 10 m/s^2 command exceeds by 0.09 deg
(braking on saturated rotors). Acceptance (SPEC): rise <= 0.5 s, overshoot <= 20 %,
settled within 5 % by 2 s, tilt <= 30 deg; ``tests/test_quadrotor.py`` checks it.

In the closed-loop runner (dt = 0.1, eta = 3, 2 x 10 agents of basic3d, same initial
states) the quadrotors stay within 0.15 m and 0.15 m/s of the point masses over 3 s
under a constant 1 m/s^2 command (up to vmax), Reynolds or CMPC; about 0.1 m of it is
the point mass's own semi-implicit Euler lead ``a t dt / 2``. Under CMPC the two
closed loops drift apart after ~5 s (the optimiser amplifies small differences), as
the paper's Fig. 5 comparison expects.

The :class:`Quadrotor` plant's ``predict`` is the point-mass model: MPC predicts
with the simplified model, as in the paper.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.core.config import QuadrotorConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.state import Array, FlockState, bound_norm
from neuroflock.plants.point_mass import PointMass


def hover_speed(q: QuadrotorConfig) -> float:
    """Rotor speed (rad/s) at which the four rotors together lift ``m g``."""
    return math.sqrt(q.mass * q.g / (4.0 * q.b))


def derivative(x: Array, u: Array, omega_r: Array, q: QuadrotorConfig) -> Array:
    """Right-hand side of paper Eq. 11.

    Args:
      x: ``(..., 12)`` state ``[x xd y yd z zd phi phid theta thetad psi psid]``.
      u: ``(..., 4)`` inputs ``[u1 u2 u3 u4]`` (N, N m, N m, N m).
      omega_r: ``(...)`` gyroscopic rotor speed Omega_r (rad/s).
    Returns:
      ``(..., 12)`` time derivative of ``x``.
    """
    xd, yd, zd = x[..., 1], x[..., 3], x[..., 5]
    phi, phid, th, thd, psi, psid = (x[..., k] for k in range(6, 12))
    u1, u2, u3, u4 = (u[..., k] for k in range(4))
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, sth = jnp.cos(th), jnp.sin(th)
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    f = u1 / q.mass
    xdd = (cphi * sth * cpsi + sphi * spsi) * f
    ydd = (cphi * sth * spsi - sphi * cpsi) * f
    zdd = -q.g + cphi * cth * f
    phidd = thd * psid * (q.iyy - q.izz) / q.ixx - q.jr / q.ixx * thd * omega_r + u2 / q.ixx
    thdd = psid * phid * (q.izz - q.ixx) / q.iyy + q.jr / q.iyy * phid * omega_r + u3 / q.iyy
    psidd = phid * thd * (q.ixx - q.iyy) / q.izz + u4 / q.izz
    return jnp.stack([xd, xdd, yd, ydd, zd, zdd, phid, phidd, thd, thdd, psid, psidd], axis=-1)


def rk4_step(x: Array, u: Array, omega_r: Array, h: float, q: QuadrotorConfig) -> Array:
    """One classical RK4 step of length ``h`` (s) of Eq. 11, ``u`` and ``omega_r`` held."""
    k1 = derivative(x, u, omega_r, q)
    k2 = derivative(x + (0.5 * h) * k1, u, omega_r, q)
    k3 = derivative(x + (0.5 * h) * k2, u, omega_r, q)
    k4 = derivative(x + h * k3, u, omega_r, q)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def inputs_from_rotors(omega: Array, q: QuadrotorConfig) -> tuple[Array, Array]:
    """Eq. 12: rotor speeds ``(..., 4)`` (rad/s) -> inputs ``(..., 4)`` and Omega_r ``(...)``."""
    w = omega * omega
    w1, w2, w3, w4 = (w[..., k] for k in range(4))
    u = jnp.stack(
        [
            q.b * (w1 + w2 + w3 + w4),
            q.arm * q.b * (w4 - w2),
            q.arm * q.b * (w3 - w1),
            q.d * (-w1 + w2 - w3 + w4),
        ],
        axis=-1,
    )
    o1, o2, o3, o4 = (omega[..., k] for k in range(4))
    omega_r = o1 + o2 + o3 + o4 if q.omega_r == "sum" else o2 + o4 - o1 - o3
    return u, omega_r


def rotor_speeds(u: Array, q: QuadrotorConfig) -> Array:
    """Inverse of Eq. 12: inputs ``(..., 4)`` -> rotor speeds ``(..., 4)`` in [0, omega_max].

    Out of reach inputs are saturated torque-first: the collective part ``u1 / (4 b)``
    of the squared speeds is clamped to ``[0, omega_max^2]``, then the differential
    part (the torques) is scaled down, direction kept, until every rotor is in range,
    so a large attitude demand cannot cost the thrust that holds altitude. A final
    clamp guards round-off. The inputs the rotors deliver
    (:func:`inputs_from_rotors`) then differ from ``u``.
    """
    wmax = q.omega_max**2
    base = jnp.clip(u[..., 0] / (4.0 * q.b), 0.0, wmax)[..., None]
    a = u[..., 1] / (q.arm * q.b)  # w4 - w2
    c = u[..., 2] / (q.arm * q.b)  # w3 - w1
    y = u[..., 3] / q.d  # (w2 + w4) - (w1 + w3)
    diff = 0.25 * jnp.stack([-y - 2.0 * c, y - 2.0 * a, -y + 2.0 * c, y + 2.0 * a], axis=-1)
    # Largest s in [0, 1] with 0 <= base + s diff <= wmax for every rotor.
    room = jnp.where(diff > 0, wmax - base, base)
    mag = jnp.abs(diff)
    scale = jnp.min(jnp.where(mag > room, room / jnp.where(mag > 0, mag, 1.0), 1.0), axis=-1)
    w = base + scale[..., None] * diff
    return jnp.sqrt(jnp.clip(w, 0.0, wmax))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QuadState:
    """Quadrotor state beyond position and velocity, and the PID's memory.

    Every array is ``(B, n, .)``: ``att`` ``[phi phid theta thetad psi psid]`` (rad,
    rad/s); ``att_int`` the attitude error integrals (rad s); ``p_ref``, ``v_ref`` the
    reference point mass (m, m/s); ``rotor`` the rotor speeds of the last inner step
    (rad/s).
    """

    att: Array
    att_int: Array
    p_ref: Array
    v_ref: Array
    rotor: Array


class StepLog(NamedTuple):
    """Per inner step outputs of :func:`pid_step` (leading axes as the state's)."""

    x: Array
    """``(..., 12)`` state after the step."""
    u: Array
    """``(..., 4)`` inputs applied (after the rotor clamp)."""
    rotor: Array
    """``(..., 4)`` rotor speeds (rad/s)."""
    att_des: Array
    """``(..., 2)`` desired roll and pitch (rad)."""


def full_state(pos: Array, vel: Array, att: Array) -> Array:
    """``(..., 3)`` x2 and ``(..., 6)`` -> the paper's ``(..., 12)`` state vector."""
    return jnp.concatenate(
        [jnp.stack([pos, vel], axis=-1).reshape(*pos.shape[:-1], 6), att], axis=-1
    )


def split_state(x: Array) -> tuple[Array, Array, Array]:
    """The paper's ``(..., 12)`` state -> position, velocity ``(..., 3)``, ``att`` ``(..., 6)``."""
    return x[..., 0:6:2], x[..., 1:6:2], x[..., 6:]


def _wrap(angle: Array) -> Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def pid_step(
    x: Array, ctrl: QuadState, acc: Array, q: QuadrotorConfig, h: float, vmax: float
) -> tuple[Array, QuadState, StepLog]:
    """One inner step: cascaded PID -> rotor speeds -> RK4 over ``h`` seconds.

    Args:
      x: ``(..., 12)`` quadrotor state.
      ctrl: the PID memory (its ``att`` is ignored: ``x`` holds the attitude).
      acc: ``(..., 3)`` commanded acceleration (m/s^2).
      h: inner step (s); ``vmax``: speed bound of the reference point mass.
    Returns:
      ``(x, ctrl, log)`` after the step.
    """
    pos, vel, att = split_state(x)
    phi, phid, th, thd, psi, psid = (att[..., k] for k in range(6))
    # Reference point mass, kept near the quadrotor (anti-windup), then advanced exactly.
    e_v = bound_norm(ctrl.v_ref - vel, q.vel_err_max)
    e_p = bound_norm(ctrl.p_ref - pos, q.pos_err_max)
    v_ref = vel + e_v
    v_new = bound_norm(v_ref + h * acc, vmax)
    a_ff = (v_new - v_ref) / h
    p_new = pos + e_p + 0.5 * h * (v_ref + v_new)
    # Outer loop: desired specific force, tilt limited, gravity compensated.
    a_des = a_ff + q.vel_p * e_v + q.vel_i * e_p
    fz = jnp.maximum(a_des[..., 2] + q.g, q.min_lift * q.g)
    fh = bound_norm(a_des[..., :2], fz[..., None] * math.tan(math.radians(q.tilt_max)))
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    fx_b = fh[..., 0] * cpsi + fh[..., 1] * spsi
    fy_b = fh[..., 0] * spsi - fh[..., 1] * cpsi
    th_d = jnp.arctan2(fx_b, fz)
    phi_d = jnp.arctan2(fy_b * jnp.cos(th_d), fz)
    # Thrust at the current attitude; the floor only guards a (not reachable) 60 deg tilt.
    u1 = q.mass * fz / jnp.maximum(jnp.cos(phi) * jnp.cos(th), 0.5)
    # Inner loop: attitude PID, derivative on the measured rates.
    err = jnp.stack([phi_d - phi, th_d - th, _wrap(-psi)], axis=-1)
    integ = jnp.clip(ctrl.att_int + h * err, -q.int_max, q.int_max)
    rates = jnp.stack([phid, thd, psid], axis=-1)
    kp = jnp.array([q.att_p, q.att_p, q.yaw_p], x.dtype)
    ki = jnp.array([q.att_i, q.att_i, q.yaw_i], x.dtype)
    kd = jnp.array([q.att_d, q.att_d, q.yaw_d], x.dtype)
    inertia = jnp.array([q.ixx, q.iyy, q.izz], x.dtype)
    torque = inertia * (kp * err + ki * integ - kd * rates)
    u_cmd = jnp.concatenate([u1[..., None], torque], axis=-1)
    rotor = rotor_speeds(u_cmd, q)
    u, omega_r = inputs_from_rotors(rotor, q)
    x_new = rk4_step(x, u, omega_r, h, q)
    ctrl = QuadState(att=ctrl.att, att_int=integ, p_ref=p_new, v_ref=v_new, rotor=rotor)
    log = StepLog(x=x_new, u=u, rotor=rotor, att_des=jnp.stack([phi_d, th_d], axis=-1))
    return x_new, ctrl, log


def hover_state(pos: Array, vel: Array, q: QuadrotorConfig) -> QuadState:
    """PID memory of quadrotors at ``pos``/``vel`` ``(..., 3)``, level, rotors at hover speed."""
    pos, vel = jnp.asarray(pos), jnp.asarray(vel)
    zeros = jnp.zeros_like(pos)
    return QuadState(
        att=jnp.zeros((*pos.shape[:-1], 6), pos.dtype),
        att_int=zeros,
        p_ref=pos,
        v_ref=vel,
        rotor=jnp.full((*pos.shape[:-1], 4), hover_speed(q), pos.dtype),
    )


def fly(
    x: Array, ctrl: QuadState, acc_seq: Array, q: QuadrotorConfig, h: float, vmax: float
) -> tuple[Array, QuadState, StepLog]:
    """Fly through ``acc_seq`` ``(S, ..., 3)``, one commanded acceleration per inner step.

    Returns the final state and memory and the :class:`StepLog` of every step, each
    with a leading axis S. For step responses and tests; the runner uses
    :meth:`Quadrotor.advance`.
    """

    def one(carry, a):
        x, c = carry
        x, c, log = pid_step(x, c, a, q, h, vmax)
        return (x, c), log

    (x, ctrl), logs = jax.lax.scan(one, (x, ctrl), acc_seq)
    return x, ctrl, logs


def check_quad_config(q: QuadrotorConfig) -> QuadrotorConfig:
    """Raise :class:`ConfigError` on out-of-range quadrotor parameters; returns ``q``."""
    positive = ("mass", "ixx", "iyy", "izz", "arm", "b", "d", "g", "omega_max")
    for name in positive:
        value = getattr(q, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ConfigError(f"plant.quad.{name} must be a positive number, got {value!r}")
    nonneg = ("jr", "vel_p", "vel_i", "att_p", "att_i", "att_d", "yaw_p", "yaw_i", "yaw_d")
    for name in (*nonneg, "vel_err_max", "pos_err_max", "int_max", "min_lift"):
        value = getattr(q, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ConfigError(f"plant.quad.{name} must be >= 0, got {value!r}")
    if not isinstance(q.substeps, int) or q.substeps < 1:
        raise ConfigError(f"plant.quad.substeps must be a positive integer, got {q.substeps!r}")
    if not 0 < q.tilt_max < 90:
        raise ConfigError(f"plant.quad.tilt_max must be in (0, 90) degrees, got {q.tilt_max!r}")
    if q.omega_r not in ("signed", "sum"):
        raise ConfigError(f"plant.quad.omega_r must be signed or sum, got {q.omega_r!r}")
    if 4 * q.b * q.omega_max**2 <= q.mass * q.g:
        raise ConfigError("plant.quad.omega_max is too low to lift the quadrotor")
    return q


@dataclass(frozen=True)
class Quadrotor:
    """Quadrotors under the cascaded PID behind the runner's plant interface (3D only).

    ``advance`` flies one control step: the commanded acceleration is held for ``eta``
    time steps of ``dt`` seconds, each ``quad.substeps`` PID + RK4 inner steps.
    ``predict`` is the point mass with the same ``dt``, ``eta``, ``vmax``, ``amax``.
    """

    dt: float = 0.1
    eta: int = 3
    vmax: float = 2.0
    amax: float = 1.5
    quad: QuadrotorConfig = field(default_factory=QuadrotorConfig)

    dim = 3
    name = "quadrotor"

    @property
    def h(self) -> float:
        """Inner step (s)."""
        return self.dt / self.quad.substeps

    @property
    def point(self) -> PointMass:
        """The simplified model MPC predicts with."""
        return PointMass(dim=3, dt=self.dt, eta=self.eta, vmax=self.vmax, amax=self.amax)

    def init(self, pos: Array, vel: Array) -> QuadState:
        """Plant state of quadrotors hovering at ``pos`` with velocity ``vel`` ``(B, n, 3)``."""
        return hover_state(pos, vel, self.quad)

    def advance(self, state: FlockState, acc: Array) -> tuple[FlockState, Array, Array]:
        """Fly ``acc`` ``(B, n, 3)`` (m/s^2) for one control step.

        Returns the new state (``pos``/``vel`` from the quadrotor state) and the
        positions and velocities after each time step, each ``(eta, B, n, 3)``.
        """
        ctrl: QuadState = state.plant
        x = full_state(state.pos, state.vel, ctrl.att)
        q, h, vmax = self.quad, self.h, self.vmax

        def inner(carry, _):
            x, c = carry
            x, c, _ = pid_step(x, c, acc, q, h, vmax)
            return (x, c), None

        def outer(carry, _):
            carry, _ = jax.lax.scan(inner, carry, None, length=q.substeps)
            p, v, _ = split_state(carry[0])
            return carry, (p, v)

        (x, ctrl), (ps, vs) = jax.lax.scan(outer, (x, ctrl), None, length=self.eta)
        pos, vel, att = split_state(x)
        ctrl = dataclasses.replace(ctrl, att=att)
        return state.replace(pos=pos, vel=vel, plant=ctrl), ps, vs

    def predict(self, pos: Array, vel: Array, acc_seq: Array) -> tuple[Array, Array]:
        """MPC's prediction model: the point mass (see :meth:`PointMass.predict`)."""
        return self.point.predict(pos, vel, acc_seq)


fly_jit = jax.jit(fly, static_argnames=("q", "h", "vmax"))


class StepResponse(NamedTuple):
    """Response of a hovering quadrotor to a step in commanded acceleration."""

    t: Array
    """``(S,)`` times of ``acc`` (s): the middles of the inner steps."""
    acc: Array
    """``(S, 3)`` achieved acceleration, finite difference of the velocity (m/s^2)."""
    tilt: Array
    """``(S,)`` largest of |roll| and |pitch| after each step (deg)."""
    rotor: Array
    """``(S, 4)`` rotor speeds (rad/s)."""
    rise: float
    """First time the acceleration along the step reaches 90 % of it (s; inf: never)."""
    overshoot: float
    """Largest excess over the step, in % of the step (>= 0)."""
    settle: float
    """Time after which the acceleration stays within 5 % of the step (s)."""
    max_tilt: float
    """Largest |roll| or |pitch| (deg)."""


def step_response(
    step: tuple[float, float, float],
    q: QuadrotorConfig | None = None,
    duration: float = 3.0,
    h: float = 0.01,
    vmax: float = math.inf,
) -> StepResponse:
    """Hover, then command the constant acceleration ``step`` (m/s^2) for ``duration`` s.

    The reference point mass is unbounded by default (``vmax = inf``) so that the
    response is the PID's alone. Figures are taken along the direction of ``step``.
    """
    q = q or QuadrotorConfig()
    a = jnp.asarray(step, jnp.float32)
    steps = round(duration / h)
    zeros = jnp.zeros(3, jnp.float32)
    x0 = full_state(zeros, zeros, jnp.zeros(6, jnp.float32))
    _, _, log = fly_jit(
        x0, hover_state(zeros, zeros, q), jnp.broadcast_to(a, (steps, 3)), q, h, vmax
    )
    x = np.concatenate([np.asarray(x0)[None], np.asarray(log.x)])
    vel = x[:, 1:6:2].astype(np.float64)
    acc = np.diff(vel, axis=0) / h
    t = (np.arange(steps) + 0.5) * h
    size = float(np.linalg.norm(step))
    along = acc @ (np.asarray(step) / size) / size  # fraction of the step
    reached = np.nonzero(along >= 0.9)[0]
    outside = np.nonzero(np.abs(along - 1.0) > 0.05)[0]
    tilt = np.degrees(np.max(np.abs(x[1:, [6, 8]]), axis=-1))
    return StepResponse(
        t=t,
        acc=acc,
        tilt=tilt,
        rotor=np.asarray(log.rotor),
        rise=float(t[reached[0]]) if reached.size else math.inf,
        overshoot=float(max(along.max() - 1.0, 0.0) * 100.0),
        settle=float(t[outside[-1]] + h) if outside.size else 0.0,
        max_tilt=float(tilt.max()),
    )
