"""Where a DNN's on-policy error lies: its error against CMPC per span of control steps.

Along the flocks a DAgger round's model flew (kept as round R+1's data, labelled by
CMPC), this prints per span of control steps the per-component mean squared error of
round R's DNN against CMPC's labels (accel^2), the labels' own mean square and the
net's: if late in the run the error equals the labels' mean square, the net explains
none of CMPC's corrections once the flock has formed.

Usage: python studies/error_by_phase.py MODEL R
(``MODEL`` written by ``train --dagger K`` with ``K > R``; DNN models.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from neuroflock.core.state import bound_norm
from neuroflock.learning import models
from neuroflock.learning.modelio import load_model

SPANS = ((0, 10), (10, 30), (30, 60), (60, 100), (100, 200), (200, None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("round", type=int, help="the round whose model is judged")
    args = ap.parse_args()
    rounds = args.model / "dagger"
    model = load_model(rounds / f"round-{args.round:03d}" / "model")
    if model.spec.arch != "dnn":
        raise SystemExit("error_by_phase judges DNN models (see lstm_state.py for LSTMs)")
    with np.load(rounds / f"round-{args.round + 1:03d}" / "data.npz", allow_pickle=False) as z:
        feats, labels = z["features"], z["labels"]  # (B, K, n, F), (B, K, n, d)
    params = models.from_tensors(model.spec, model.tensors)
    x = ((feats - model.x_norm.mean) / model.x_norm.std).reshape(-1, feats.shape[-1])
    y = np.asarray(models.apply(model.spec, params, jnp.asarray(x)))
    y = y * model.y_norm.std + model.y_norm.mean
    amax = float(model.meta["plant"]["amax"])
    y = np.asarray(bound_norm(jnp.asarray(y), amax)).reshape(labels.shape)
    err = ((y - labels) ** 2).mean(-1)  # (B, K, n)
    print("steps      MSE     labels^2  net^2")
    for a, b in SPANS:
        s = slice(a, b)
        print(
            f"{a:>3}-{b or labels.shape[1]:<4} {err[:, s].mean():8.4f} "
            f"{(labels[:, s] ** 2).mean():8.4f} {(y[:, s] ** 2).mean():8.4f}"
        )


if __name__ == "__main__":
    main()
