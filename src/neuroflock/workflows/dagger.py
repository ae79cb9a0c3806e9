"""DAgger for the DNC: roll out the learner, label its states with CMPC, retrain.

Round r (Ross et al., 2011, with beta = 0: the learner alone drives the flocks):

1. ``runs`` new flocks (the dataset's config and seed, runs continuing after the
   dataset's last run, so their ``(seed, run)`` pairs are new) are flown by the
   current DNC for the dataset's K control steps; a round may fly fewer, larger
   flocks (``agents``), each cut into runs of the dataset's n agents;
2. at every visited state CMPC computes its action (warm-started from its own
   previous solution along the learner's trajectory), bounded by amax: the label;
3. the new runs join the data (20% of them, by run, join the validation runs; the
   earlier split is kept), and the model is retrained from its current weights and
   normalisers.

Recorded per round in ``model.json`` (``dagger``): the learner's on-policy error
(mean squared difference between its action and CMPC's on the states it visited,
accel^2) and the retrained validation metrics.

Every finished round is kept in ``OUT/dagger/round-RRR/``: ``data.npz`` (the round's
features and CMPC labels, read back with ``allow_pickle=False``), ``model/`` (the
model retrained in that round) and ``round.json`` (written last: the round's record
and a fingerprint of the base model, the training config and the runs per round).
Run again, ``dagger`` reuses the finished rounds whose fingerprint matches and goes
on from the last one: a killed run loses at most the round in progress, and asking
for more rounds extends a finished run. Rounds of another base model or config stop
it with a clear error (``fresh=True``, ``train --fresh``, discards them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from neuroflock.controllers import make_controller
from neuroflock.controllers.disturbance import compensate
from neuroflock.controllers.dnc import make_dnc
from neuroflock.controllers.perturb import observed_features, wrap_command, wrap_observation
from neuroflock.core.config import PerturbConfig
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import atomic_path, write_json
from neuroflock.core.state import bound_norm
from neuroflock.learning.modelio import TrainedModel, load_model, save_model
from neuroflock.plants import make_plant
from neuroflock.scenarios import initial_state, scenario_of
from neuroflock.simulation import make_dynamics, world_step
from neuroflock.workflows.train.config import SESSION_FIELDS, TrainConfig, config_identity
from neuroflock.workflows.train.fit import FitStart, fit
from neuroflock.workflows.train.recipe import DaggerRecipe, parse_agents

ROUNDS_DIR = "dagger"
ROUND_FORMAT = "neuroflock-dagger-round-v1"


@partial(jax.jit, static_argnames=("learner", "teacher", "dyn", "steps"))
def _fly_and_label(learner, teacher, dyn, steps, l_params, t_params, state):

    def body(c, _):
        s, lc, tc = c
        # What the learner sees (perturbed, when it flies perturbed); the teacher
        # labels the true state.
        feats = observed_features(learner, l_params, s, lc)
        acc, lc = learner.step(l_params, s, lc)
        label, tc = teacher.step(t_params, s, tc)
        label = bound_norm(label, dyn.plant.amax)
        extra = learner.disturbance(lc) if hasattr(learner, "disturbance") else None
        s, _ = world_step(dyn, s, acc, extra)
        return (s, lc, tc), (feats, label, bound_norm(acc, dyn.plant.amax))

    carry = (state, learner.init(l_params, state), teacher.init(t_params, state))
    _, (feats, labels, acts) = jax.lax.scan(body, carry, None, length=steps)
    # (K, B, n, .) -> (B, K, n, .)
    return tuple(jnp.moveaxis(a, 0, 1) for a in (feats, labels, acts))


def rollout_and_label(model: TrainedModel, cfg: Any) -> tuple[np.ndarray, np.ndarray, float]:
    """Fly ``cfg.runs`` flocks with ``model``; CMPC labels every visited state.

    Returns features ``(B, K, n, F)``, labels ``(B, K, n, d)`` and the learner's
    on-policy MSE against the labels (accel^2).
    """

    scen = scenario_of(cfg)
    clean = dataclasses.replace(cfg, controller="cmpc", perturb=PerturbConfig())
    teacher, t_params = make_controller(clean, scen)
    learner, l_params = make_dnc(model, scen, cfg.plant.amax)
    # cfg.perturb (if any) perturbs the learner's flight, never the teacher's view.
    as_dnc = dataclasses.replace(cfg, controller="dnc")
    learner, l_params = wrap_observation(learner, l_params, as_dnc)
    learner, l_params = wrap_command(*compensate(learner, l_params, cfg), cfg)
    dyn = make_dynamics(make_plant(cfg.plant, scen.dim), scen, cfg.scenario.predator_factor)
    feats, labels, acts = _fly_and_label(
        learner, teacher, dyn, cfg.control_steps, l_params, t_params, initial_state(cfg)
    )
    feats, labels = np.asarray(feats, np.float32), np.asarray(labels, np.float32)
    err = float(np.mean(np.sum((np.asarray(acts) - labels) ** 2, axis=-1)) / labels.shape[-1])
    return feats, labels, err


@dataclasses.dataclass(frozen=True)
class FitInputs:
    """What the first fit was given where it is not the dataset's own.

    Attributes:
      features: the dataset's features re-encoded (None: ``ds.features``).
      meta: the dataset metadata as given to :func:`~neuroflock.workflows.train.fit.fit`
        (None: ``ds.meta``).
    """

    features: Any = None
    meta: dict[str, Any] | None = None


def dagger(
    model: TrainedModel,
    ds: Any,
    cfg: TrainConfig,
    out: str | Path | None,
    settings: DaggerRecipe,
    *,
    progress: bool = True,
    given: FitInputs | None = None,
    fresh: bool = False,
) -> TrainedModel:
    """``settings.rounds`` DAgger rounds from ``model`` trained on dataset ``ds``.

    Args:
      model: the model trained on ``ds`` (its split is kept).
      ds: the dataset (``neuroflock.workflows.dataset.reader.Dataset``): config and labels.
      cfg: the :class:`~neuroflock.workflows.train.config.TrainConfig` of every retraining.
      out: model folder for the final model (None: not saved).
      settings: the recipe's DAgger settings
        (:class:`~neuroflock.workflows.train.recipe.DaggerRecipe`):

        - ``rounds``, ``runs``: number of rounds and new runs of n agents per round (a
          round of larger flocks of N agents flies ``max(1, round(runs n / N))`` of them);
        - ``epochs``: epoch budget of each retraining (0: ``cfg.epochs``);
        - ``perturb``: the learner flies its rollouts under these perturbations (sensing
          noise, delay, dropout, actuation noise, wind) and is trained on what it
          sensed; CMPC labels the true state (issue #29, docs/robustness.md);
        - ``perturb_every``: only every k-th round (1, 1+k, ...) flies perturbed, the
          others clean, so the aggregate keeps both distributions (1: every round);
        - ``agents``: flock size of every round's rollouts, or one per round ('': the
          dataset's n; :func:`~neuroflock.workflows.train.recipe.parse_agents`),
          multiples of n (:func:`round_plan`, :func:`split_flocks`): in a larger flock
          an agent's K tokens cut off the rest, which 30-agent data never show (issue
          #27). Kept rounds record their size; another one is refused.
      given: the features and metadata the first fit was given where they are not
        ``ds``'s own (:class:`FitInputs`).
      fresh: discard the finished rounds kept in ``out`` instead of resuming them.
    Returns:
      The retrained model after the last round.
    """
    features, meta = (given.features, given.meta) if given is not None else (None, None)
    rounds, runs, perturb, every = (
        settings.rounds,
        settings.runs,
        settings.perturb,
        settings.perturb_every,
    )
    if settings.epochs:
        cfg = dataclasses.replace(cfg, epochs=settings.epochs)
    base = ds.config
    if model.encoding != (meta or ds.meta).get("encoding", model.encoding):
        raise ValueError("model and dataset encodings differ")
    n = int(ds.labels.shape[2])
    sizes, flocks, new_rows = round_plan(parse_agents(settings.agents, rounds), rounds, runs, n)
    feat_buf, label_buf, filled = _aggregate(ds, features, sum(new_rows))
    meta = dict(meta or ds.meta)
    seeds = dict(meta.get("seeds", {}))
    pool = _Pool.start(feat_buf, label_buf, filled, model, seeds, base)
    if every < 1:
        raise ConfigError(f"perturb_every must be at least 1, got {every}")
    tag = _fingerprint(model, cfg, runs, perturb, every)
    base_wall = _training_wall(model)
    kept = _kept_rounds(Path(out) / ROUNDS_DIR, tag, fresh) if out is not None else []
    history = []
    for r in range(rounds):
        flown = perturb if r % every == 0 else PerturbConfig()
        rc = _round_config(base, flocks[r], sizes[r], pool.next_run, flown)
        rdir = Path(out) / ROUNDS_DIR / f"round-{r + 1:03d}" if out is not None else None
        resumed = r < len(kept)
        t0 = time.perf_counter()
        f_new, l_new, on_policy = _round_data(model, rc, rdir, kept[r] if resumed else None, n)
        feats, labels = pool.add(cfg, r, f_new, l_new, new_rows[r], flocks[r])
        seeds["runs"] = pool.run_ids
        if resumed:
            model = load_model(rdir / "model")
            history.append({k: v for k, v in kept[r].items() if k not in ("format", "tag")})
            if progress:
                print(f"dagger round {r + 1}/{rounds}: kept from {rdir}", flush=True)
            continue
        meta_r = dict(meta, seeds=seeds, dagger_rounds=r + 1)
        start = FitStart(init=model, split=pool.split())
        model = fit(feats, labels, meta_r, cfg, None, progress=progress, start=start)
        m = model.meta["metrics"]
        entry = _round_entry(r, rc.first_run, flocks[r], on_policy, m, time.perf_counter() - t0)
        entry.update({"agents": sizes[r]} if sizes[r] != n else {})
        history.append(entry)
        if rdir is not None:
            _keep_round(rdir, f_new, l_new, model, {"format": ROUND_FORMAT, "tag": tag, **entry})
        if progress:
            print(
                f"dagger round {r + 1}/{rounds}: on-policy MSE {on_policy:.4g}, "
                f"retrained val MSE {m['val_mse']:.4g}",
                flush=True,
            )
    model = dataclasses.replace(
        model, meta=_final_meta(model.meta, history, perturb, every, base_wall)
    )
    if out is not None:
        save_model(out, model)
    return model


@dataclasses.dataclass
class _Pool:
    """What every retraining sees, grown round by round: the feature and label buffers
    (sized for every round, the first ``filled`` rows in use: :func:`_aggregate`), the
    training and validation runs (the model's split, then each round's new runs), every
    run's id and the next new run's."""

    feats: np.ndarray
    labels: np.ndarray
    filled: int
    train_runs: list[int]
    val_runs: list[int]
    run_ids: list[int]
    next_run: int

    @classmethod
    def start(
        cls,
        feats: np.ndarray,
        labels: np.ndarray,
        filled: int,
        model: TrainedModel,
        seeds: dict[str, Any],
        base: Any,
    ) -> _Pool:
        """The pool of the dataset (config ``base``, its ``seeds`` record) and ``model``'s split."""
        run_ids = list(seeds.get("runs", range(base.first_run, base.first_run + base.runs)))
        return cls(
            feats,
            labels,
            filled,
            list(model.meta["data"]["train_runs"]),
            list(model.meta["data"]["val_runs"]),
            run_ids,
            max(run_ids) + 1 if run_ids else base.first_run + base.runs,
        )

    def add(
        self, cfg: Any, r: int, f_new: np.ndarray, l_new: np.ndarray, rows: int, flocks: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Round ``r``'s ``rows`` new runs (``flocks`` flown) joined: the features and
        labels of every run so far (views of the buffers, no copy)."""
        first = self.filled
        self.feats[first : first + rows], self.labels[first : first + rows] = f_new, l_new
        self.filled += rows
        new_val, new_train = _split_new(cfg, r, rows, first)
        self.val_runs += new_val
        self.train_runs += new_train
        self.run_ids += list(range(self.next_run, self.next_run + flocks))
        self.next_run += flocks
        return self.feats[: self.filled], self.labels[: self.filled]

    def split(self) -> tuple[np.ndarray, np.ndarray]:
        """The training and validation runs, as ``fit``'s ``split``."""
        return np.asarray(self.train_runs), np.asarray(self.val_runs)


def _training_wall(model: TrainedModel) -> Any:
    """The base model's training wall time (s) as its metadata records it, or None."""
    base_wall = (model.meta.get("provenance") or {}).get("training_wall_seconds")
    if base_wall is None:
        base_wall = (model.meta.get("metrics") or {}).get("wall_seconds")
    return base_wall


def _round_config(base: Any, flocks: int, agents: int, first_run: int, perturb: Any) -> Any:
    """The run config of one round's rollouts: ``flocks`` new runs of ``agents`` agents
    from run ``first_run`` on, flown under ``perturb``, labelled by CMPC."""
    sc = dataclasses.replace(base.scenario, agents=agents)
    return dataclasses.replace(
        base, runs=flocks, first_run=first_run, controller="cmpc", perturb=perturb, scenario=sc
    )


def _split_new(cfg: Any, r: int, rows: int, first: int) -> tuple[list[int], list[int]]:
    """Round ``r``'s new runs ``first .. first + rows - 1`` drawn into validation and
    training runs (a ``val_fraction`` share, at least one, of more than one run)."""
    new = np.random.default_rng([cfg.seed, 2, r]).permutation(rows) + first
    n_val = max(1, round(cfg.val_fraction * rows)) if rows > 1 else 0
    return sorted(int(i) for i in new[:n_val]), sorted(int(i) for i in new[n_val:])


def _round_data(
    model: TrainedModel, rc: Any, rdir: Path | None, kept: dict[str, Any] | None, n: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """A round's features and labels as runs of ``n`` agents, and the learner's on-policy
    error: read back from ``rdir`` when the round is ``kept`` (its record), else flown
    (config ``rc``) and labelled. A kept round of another flock size is refused."""
    if kept is None:
        f_new, l_new, on_policy = rollout_and_label(model, rc)
        return split_flocks(f_new, n), split_flocks(l_new, n), on_policy
    flown, asked = kept.get("agents", n), rc.scenario.agents
    if flown != asked:
        raise ConfigError(
            f"{str(rdir)!r} flew {flown} agents, this run asks for {asked} in round "
            f"{kept['round']}; use another --out or --fresh to discard it"
        )
    with np.load(rdir / "data.npz", allow_pickle=False) as z:
        return z["features"], z["labels"], kept["on_policy_mse"]


def round_plan(
    agents: int | Sequence[int], rounds: int, runs: int, n: int
) -> tuple[list[int], list[int], list[int]]:
    """Per round: flock size, flocks flown and runs of ``n`` agents they add.

    ``agents``: one size for all rounds (0: ``n``) or one per round, each a multiple of
    ``n`` (ConfigError, one line, otherwise). A round of ``n`` flies ``runs`` flocks, one
    of N > n flies ``max(1, round(runs n / N))``: about as many agent trajectories.
    """
    sizes = [agents] * rounds if isinstance(agents, int) else [int(a) for a in agents]
    if len(sizes) != rounds:
        raise ConfigError(f"{len(sizes)} DAgger flock sizes given for {rounds} rounds")
    sizes = [a or n for a in sizes]
    for a in sizes:
        if a < n or a % n:
            raise ConfigError(
                f"DAgger flocks must be a multiple of the dataset's {n} agents, got {a}"
            )
    flocks = [runs if a == n else max(1, round(runs * n / a)) for a in sizes]
    return sizes, flocks, [f * a // n for f, a in zip(flocks, sizes, strict=True)]


def split_flocks(a: np.ndarray, n: int) -> np.ndarray:
    """``(B, K, m n, ...)`` flocks -> ``(B m, K, n, ...)`` runs of n agents each: flock
    b's agents ``g n .. (g + 1) n - 1`` become row ``b m + g``."""
    b, k, big = a.shape[:3]
    g = big // n
    a = a.reshape(b, k, g, n, *a.shape[3:])
    return np.moveaxis(a, 2, 1).reshape(b * g, k, n, *a.shape[4:])


def _aggregate(ds: Any, features: Any, extra: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Feature and label buffers for the dataset's runs and ``extra`` runs of rounds,
    the dataset's rows filled; and how many rows that is.

    The aggregate lives in buffers sized for every round, filled round by round: a
    concatenation per round copied the whole aggregate (0.7 GB by round 40, seconds of
    page faults each) and made a resumed run's kept rounds cost O(rounds^2).
    """
    base_f = np.asarray((ds.features if features is None else features)[:], np.float32)
    base_l = np.asarray(ds.labels[:], np.float32)
    filled = base_f.shape[0]
    feat_buf = np.empty((filled + extra, *base_f.shape[1:]), np.float32)
    label_buf = np.empty((filled + extra, *base_l.shape[1:]), np.float32)
    feat_buf[:filled], label_buf[:filled] = base_f, base_l
    return feat_buf, label_buf, filled


def _round_entry(
    r: int, first_run: int, runs: int, on_policy: float, m: dict[str, Any], seconds: float
) -> dict[str, Any]:
    """Round ``r``'s record (0-based ``r``): its new runs, the learner's on-policy error,
    the retrained metrics ``m`` and the round's wall time."""
    return {
        "round": r + 1,
        "new_runs": [int(first_run), int(first_run + runs - 1)],
        "on_policy_mse": on_policy,
        "val_loss": m["val_loss"],
        "val_mse": m["val_mse"],
        "epochs": m["epochs"],
        "optimizer_steps": m["optimizer_steps"],
        "wall_seconds": round(seconds, 2),
    }


def _final_meta(
    meta: dict[str, Any],
    history: list[dict[str, Any]],
    perturb: PerturbConfig,
    perturb_every: int,
    base_wall: float | None,
) -> dict[str, Any]:
    """The last round's ``model.json`` with every round's record, the rollouts'
    perturbations (if any) and the whole training's wall time."""
    meta_out = {**meta, "dagger": history}
    if perturb != PerturbConfig():
        meta_out["dagger_perturb"] = {**dataclasses.asdict(perturb), "every": perturb_every}
    if "provenance" in meta:
        # The whole training's wall time: the first fit's plus every round's (labelling
        # and retraining), the figure the report and `neuroflock models` quote.
        first = float(base_wall or 0.0)
        total = first + sum(float(e["wall_seconds"]) for e in history)
        meta_out["provenance"] = {
            **meta["provenance"],
            "training_wall_seconds": round(total, 2),
        }
    return meta_out


def _fingerprint(
    model: TrainedModel, cfg: Any, runs: int, perturb: Any = None, every: int = 1
) -> str:
    """Identity of a DAgger run: the base model's weights, the retraining config, runs,
    and the rollouts' perturbations when there are any (so earlier tags still match).
    Flock sizes are checked round by round instead (a longer schedule extends a run)."""
    h = hashlib.sha256()
    for name in sorted(model.tensors):
        h.update(name.encode())
        h.update(np.ascontiguousarray(model.tensors[name], np.float32).tobytes())
    for norm in (model.x_norm, model.y_norm):
        h.update(np.ascontiguousarray(norm.mean, np.float32).tobytes())
        h.update(np.ascontiguousarray(norm.std, np.float32).tobytes())

    # Budgets and patience may change between sessions without changing the rounds.
    fields = {k: v for k, v in config_identity(cfg).items() if k not in SESSION_FIELDS}
    h.update(json.dumps([fields, runs], sort_keys=True).encode())
    if perturb is not None and perturb != PerturbConfig():
        h.update(json.dumps(dataclasses.asdict(perturb), sort_keys=True).encode())
        if every != 1:
            h.update(f"every {every}".encode())
    return h.hexdigest()[:16]


def _kept_rounds(folder: Path, tag: str, fresh: bool) -> list[dict[str, Any]]:
    """Records of the finished rounds 1, 2, ... kept in ``folder`` (consecutive, this tag)."""
    if fresh and folder.exists():
        shutil.rmtree(folder)
    kept: list[dict[str, Any]] = []
    while True:
        path = folder / f"round-{len(kept) + 1:03d}" / "round.json"
        if not path.is_file():
            return kept
        try:
            entry = json.loads(path.read_text())
            ok = entry["format"] == ROUND_FORMAT and entry["round"] == len(kept) + 1
        except (OSError, ValueError, KeyError, TypeError):
            ok = False
        if not ok:
            raise ConfigError(f"{str(path)!r} is not a DAgger round record of this version")
        if entry["tag"] != tag:
            raise ConfigError(
                f"{str(folder)!r} holds DAgger rounds of another base model or training "
                "config; use another --out or --fresh to discard them"
            )
        kept.append(entry)


def _keep_round(
    rdir: Path, feats: np.ndarray, labels: np.ndarray, model: TrainedModel, entry: dict
) -> None:
    """Write one finished round; ``round.json`` last, so a partial round is not reused."""
    rdir.mkdir(parents=True, exist_ok=True)
    with atomic_path(rdir / "data.npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, features=feats, labels=labels)
    save_model(rdir / "model", model)
    write_json(rdir / "round.json", entry)
