"""What each reproduce stage does: generate a scenario's data, train a model, evaluate,
Fig. 5, the size and robustness sweeps. Every work is picklable (a module-level
function or a partial of one) where it may run in a pool process.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from collections.abc import Callable
from pathlib import Path

from neuroflock.core.config import TRAIN_SEED, RunConfig, run_identity
from neuroflock.core.progress import ControllerBars
from neuroflock.workflows.compare_plants import compare_plants
from neuroflock.workflows.dagger import dagger
from neuroflock.workflows.dataset.generation import generate
from neuroflock.workflows.dataset.reader import open_dataset
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.reproduce.profiles import Profile
from neuroflock.workflows.reproduce.stages import StageJob, Stages, spec_hash
from neuroflock.workflows.robustness import parse_sweep, perturb_sweep
from neuroflock.workflows.sizes import size_sweep
from neuroflock.workflows.train.config import TrainConfig, config_identity
from neuroflock.workflows.train.fit import fit
from neuroflock.workflows.train.recipe import DaggerRecipe


def _evaluate_stage(
    folder: Path, *, cfg: RunConfig, specs: list[str], animate: bool, name: str, timed: bool
) -> None:
    """An evaluation stage's work: every controller of ``specs`` with a progress bar
    each (``NAME: LABEL``), closed before the stage reports its end."""
    bars = ControllerBars(cfg.control_steps, prefix=f"{name}: ")
    try:
        evaluate(
            cfg,
            parse_controllers(",".join(specs)),
            folder,
            animate_run=0 if animate else None,
            progress=bars,
            time_steps=timed,
        )
    finally:
        bars.close()


def evaluation_work(
    cfg: RunConfig, specs: list[str], animate: bool, name: str, timed: bool = False
) -> Callable[[Path], None]:
    """The (picklable) work of an evaluation stage, see :func:`_evaluate_stage`."""
    return functools.partial(
        _evaluate_stage, cfg=cfg, specs=list(specs), animate=animate, name=name, timed=timed
    )


def fig5_work(folder: Path, *, cfg: RunConfig, specs: list[str]) -> None:
    """Fig. 5's stage: the controllers on point masses and quadrotors."""
    compare_plants(cfg, parse_controllers(",".join(specs)), folder)


def sizes_work(cfg: RunConfig, specs: list[str], sizes: tuple[int, ...]) -> Callable[[Path], None]:
    """The work of the size-sweep stage, with a progress bar per (size, controller)."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix="sizes: ")
        try:
            size_sweep(cfg, parse_controllers(",".join(specs)), sizes, folder, progress=bars)
        finally:
            bars.close()

    return work


def robustness_work(
    cfg: RunConfig, specs: list[str], sweeps: tuple[str, ...]
) -> Callable[[Path], None]:
    """The robustness stage's work: each sweep into one folder (shared level-0 rows;
    a killed stage resumes from its finished rows)."""

    def work(folder: Path) -> None:
        bars = ControllerBars(cfg.control_steps, prefix="robustness: ")
        try:
            for text in sweeps:
                kind, levels = parse_sweep(text)
                perturb_sweep(
                    cfg, parse_controllers(",".join(specs)), kind, levels, folder, progress=bars
                )
        finally:
            bars.close()

    return work


def model_hash(model: Path) -> str:
    meta = model / "model.json"
    return hashlib.sha256(meta.read_bytes()).hexdigest() if meta.exists() else ""


def _train_work(
    folder: Path,
    *,
    data_dir: Path,
    cfg: TrainConfig,
    rounds: int,
    runs: int,
    epochs: int,
) -> None:
    """A model stage's work: the first fit on ``data_dir/store``, then ``rounds``
    DAgger rounds of ``runs`` flocks and ``epochs`` epochs each."""
    ds = open_dataset(data_dir / "store")
    model = fit(ds.features, ds.labels, ds.meta, cfg, folder / "model")
    if rounds:
        settings = DaggerRecipe(rounds=rounds, runs=runs, epochs=epochs)
        dagger(model, ds, cfg, folder / "model", settings)


def data_and_models(
    root: Path,
    scen: str,
    data_cfg: RunConfig,
    names: list[tuple[str, str, int]],
    profile: Profile,
    workers: int,
    say: Callable[[str], None],
    stage: Stages | None = None,
) -> tuple[list[Path], list[StageJob]]:
    """Run stage ``data/SCEN`` (CMPC on the training seed); return the model paths and
    the stages ``models/NAME`` that train them (for :meth:`Stages.run_all`).

    ``stage`` runs the data stage (counted and timed); None: plain :func:`run_stage`."""
    if stage is None:
        stage = Stages(0, say)  # no planned total: its counter reads [k/k]

    data_cfg = dataclasses.replace(data_cfg, controller="cmpc", seed=TRAIN_SEED, first_run=0)
    # The teacher's own settings (DAgger labels with the dataset's config, so they too).
    data_cfg = profile.teacher_config(scen, data_cfg)
    data_dir = root / "data" / scen
    say(f"== data {scen}: {data_cfg.runs} CMPC runs x {data_cfg.time:g} time units")
    stage(
        data_dir,
        {"stage": "data", "config": run_identity(data_cfg), "chunk_runs": profile.chunk_runs},
        lambda folder: generate(
            data_cfg,
            folder / "store",
            chunk_runs=profile.chunk_runs,
            workers=workers,
            ray_address=stage.executor.address if stage.executor is not None else None,
        ),
    )
    paths, jobs = [], []
    for name, arch, seed in names:
        minutes, epochs, rounds, retrain_epochs = profile.budget(arch, scen)
        # The profile's [train] overrides, completed per model: the spec hashes all of it.
        tcfg = dataclasses.replace(
            profile.train_for(scen), arch=arch, seed=seed, budget_minutes=minutes, epochs=epochs
        )
        say(f"== train {name}: {arch}, {minutes:g} min budget per fit")
        mdir = root / "models" / name
        spec = {
            "stage": "train",
            "train": config_identity(tcfg),
            "dagger": [profile.dagger_runs, retrain_epochs],
            "dagger_rounds": rounds,
            # The LSTM's minibatch became batch // window windows (was: batch windows).
            **({"minibatch": "samples"} if arch == "lstm" else {}),
            "data": spec_hash({"c": run_identity(data_cfg)}),
        }
        work = functools.partial(
            _train_work,
            data_dir=data_dir,
            cfg=tcfg,
            rounds=rounds,
            runs=profile.dagger_runs,
            epochs=retrain_epochs,
        )
        # Kept DAgger rounds are reused when only their number changes.
        jobs.append(StageJob(mdir, spec, work, resumable=("dagger_rounds",)))
        paths.append(mdir / "model")
    return paths, jobs
