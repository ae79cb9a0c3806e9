"""Step response of the quadrotor's cascaded PID (SPEC section 1 acceptance).

Usage: python benchmarks/pid_step.py [--duration 3] [--out pid_step.png]

A quadrotor hovers at the origin; at t = 0 the commanded acceleration steps to
1 m/s^2 along x, y or z (the reference point mass unbounded, so the figures are the
PID's alone). The achieved acceleration is the finite difference of the velocity over
each inner step (0.01 s). Printed per step: rise time to 90 %, overshoot, time after
which it stays within 5 %, largest |roll| or |pitch|, and the rotor speed range; then
the largest tilt under a saturating 10 m/s^2 command (the 30 degree tilt limit).
Acceptance: rise <= 0.5 s, overshoot <= 20 %, settled by 2 s, tilt <= 30 degrees.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from neuroflock.core.config import QuadrotorConfig
from neuroflock.plants.quadrotor import hover_speed, step_response

STEPS = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0, help="seconds after the step")
    ap.add_argument("--out", type=Path, default=None, help="save a PNG plot here")
    args = ap.parse_args()
    q = QuadrotorConfig()
    h = 0.1 / q.substeps  # the runner's default dt = 0.1
    print(
        f"quadrotor PID, inner step {h:.3f} s; hover {hover_speed(q):.1f} rad/s, "
        f"omega_max {q.omega_max:.0f} rad/s"
    )
    print(f"{'step':16s} {'rise90':>8s} {'overshoot':>10s} {'settle5':>8s} {'tilt':>8s}  rotors")
    responses = {}
    for axis, step in STEPS.items():
        r = step_response(step, q, duration=args.duration, h=h)
        responses[axis] = r
        print(
            f"1 m/s^2 along {axis}  {r.rise:7.3f}s {r.overshoot:9.1f}% {r.settle:7.3f}s "
            f"{r.max_tilt:6.2f}deg  {r.rotor.min():.1f}-{r.rotor.max():.1f} rad/s"
        )
    sat = step_response((10.0, 0.0, 0.0), q, duration=args.duration, h=h)
    print(
        f"10 m/s^2 along x (tilt-limited): max tilt {sat.max_tilt:.2f} deg "
        f"(limit {q.tilt_max:.0f}), rotors {sat.rotor.min():.1f}-{sat.rotor.max():.1f} rad/s"
    )
    if args.out is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
        for k, (axis, r) in enumerate(responses.items()):
            ax1.plot(r.t, r.acc[:, k], label=f"step along {axis}")
            ax2.plot(r.t, r.tilt, label=f"step along {axis}")
        for level in (0.9, 0.95, 1.05, 1.2):
            ax1.axhline(level, color="grey", lw=0.5, ls=":")
        ax1.set_ylabel("achieved acceleration (m/s^2)")
        ax2.set_ylabel("max |roll|, |pitch| (deg)")
        ax2.set_xlabel("time after the step (s)")
        ax1.legend()
        fig.tight_layout()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.out, dpi=120)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
