"""Does the LSTM's state drift over a long rollout? Stateful vs windowed error by time.

Training shows the LSTM windows of W control steps that start from the zero state; the
controller runs it statefully over the whole run. Along the flocks a DAgger round's
model flew (kept as round R+1's data, labelled by CMPC), this prints the mean squared
error (accel^2) against CMPC's labels of both executions per span of control steps:
if the stateful one grows worse than the windowed one late in the run, the state
drifts into values training never produced.

Usage: python studies/lstm_state.py MODEL R [--flocks 6]
(``MODEL`` written by ``train --arch lstm --dagger K`` with ``K > R``.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

SPANS = ((0, 16), (16, 64), (64, 160), (160, None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("round", type=int, help="the round whose model is judged")
    ap.add_argument("--flocks", type=int, default=6)
    args = ap.parse_args()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from neuroflock.controllers.dnc import dnc_params
    from neuroflock.learning import models
    from neuroflock.learning.modelio import load_model

    rounds = args.model / "dagger"
    model = load_model(rounds / f"round-{args.round:03d}" / "model")
    if model.spec.arch != "lstm":
        raise SystemExit(f"{args.model}: not an LSTM")
    with np.load(rounds / f"round-{args.round + 1:03d}" / "data.npz") as z:
        feats, labels = z["features"][: args.flocks], z["labels"][: args.flocks]
    p = dnc_params(model)
    xn = (feats - np.asarray(p["x_mean"])) / np.asarray(p["x_std"])  # (B, K, n, F)
    b, k, n, f = xn.shape
    spec, w = model.spec, model.spec.window

    lstm = jax.jit(lambda net, x: models.apply_lstm(spec, net, x))  # from the zero state
    # The whole run as one sequence per agent: (B, n, K, F), as the controller runs it.
    ys = np.asarray(lstm(p["net"], jnp.asarray(xn.transpose(0, 2, 1, 3)))).transpose(0, 2, 1, 3)
    kw = (k // w) * w  # windows of W steps from the zero state, as in training
    xw = xn[:, :kw].reshape(b, kw // w, w, n, f).transpose(0, 1, 3, 2, 4)
    yw = np.asarray(lstm(p["net"], jnp.asarray(xw))).transpose(0, 1, 3, 2, 4).reshape(b, kw, n, -1)
    scale, shift = np.asarray(p["y_std"]), np.asarray(p["y_mean"])
    print(f"{args.model} round {args.round}: {b} flocks x {k} control steps, W = {w}")
    for name, y in (("stateful", ys[:, :kw]), ("windowed", yw)):
        err = np.mean((y * scale + shift - labels[:, :kw]) ** 2, axis=(0, 2, 3))
        spans = ", ".join(f"steps {a}-{e or kw}: {err[a:e].mean():.4f}" for a, e in SPANS)
        print(f"{name}: {spans}")


if __name__ == "__main__":
    main()
