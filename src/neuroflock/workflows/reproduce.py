"""``neuroflock reproduce``: the paper's whole chain in one command, stage by stage.

Stages (each in its own folder under REPORT, each skipped on a rerun when its
config hash matches a finished stage; generation and training also resume inside a
stage after a kill):

1. ``data/SCENARIO``: CMPC training data (seed 1; evaluation uses seed 0, so no
   evaluation state was seen in training);
2. ``models/SCENARIO-ARCH[-sSEED]``: DNN and LSTM DNCs;
3. ``eval/KEY``: every controller (CMPC, DMPC, Reynolds, the DNCs) from the same
   initial states: Tables I-III, Fig. 3, generalisation to 35 agents and to 10
   obstacles, with step times;
4. ``index.html``: the self-contained report with the paper's numbers beside ours and
   a PASS/FAIL line per claim.

The evaluation configs come from ``configs/paper/*.toml`` (one per table/figure);
a profile scales them: ``quick`` (10 runs per controller, shorter data and training
budgets; about 10 minutes on 2 cores) or ``paper`` (the paper's sizes).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from neuroflock.core.config import TRAIN_SEED, RunConfig, load_config, to_dict
from neuroflock.core.errors import ConfigError
from neuroflock.core.io import write_json
from neuroflock.core.version import __version__
from neuroflock.workflows.compare_plants import compare_plants
from neuroflock.workflows.dagger import dagger
from neuroflock.workflows.dataset import generate, open_dataset
from neuroflock.workflows.evaluate import evaluate, parse_controllers
from neuroflock.workflows.report import write_report
from neuroflock.workflows.sizes import size_sweep
from neuroflock.workflows.train import TrainConfig, fit

CONFIG_DIR = Path(__file__).resolve().parents[3] / "configs" / "paper"
"""Where the per-table configs live in a source checkout."""

#: Evaluation key -> (config file, scenario trained on).
EVALUATIONS: dict[str, tuple[str, str]] = {
    "basic": ("table1_basic.toml", "basic"),
    "collision": ("table2_collision.toml", "collision"),
    "obstacles": ("table3_obstacles.toml", "obstacles"),
    "predator": ("table3_predator.toml", "predator"),
    "collision_n35": ("generalisation_35_agents.toml", "collision"),
    "obstacles_m10": ("generalisation_10_obstacles.toml", "obstacles"),
}


@dataclass(frozen=True)
class Profile:
    """How far a reproduction scales the paper's experiment."""

    name: str
    data_runs: int
    """CMPC training runs per scenario (paper: 100)."""
    data_time: float
    """Time units per training run (paper: 100)."""
    eval_runs: int
    """Evaluation runs per controller (paper: 100; never below 10)."""
    eval_time: float
    """Time units per evaluation run (paper: 100)."""
    dnn_minutes: float
    lstm_minutes: float
    """Wall-clock budget of each fit (the first and every DAgger retraining)."""
    epochs: int
    """Epoch budget of the first fit (Adam lr 1e-3, cosine decay: a documented deviation
    from the paper's constant 1e-4, which learns far slower within the budget)."""
    dagger_rounds: int
    """DAgger rounds after the first fit (0: plain behaviour cloning, as the paper)."""
    dagger_runs: int
    """New flocks rolled out by the learner and labelled by CMPC per round."""
    dagger_epochs: int
    """Epoch budget of each DAgger retraining."""
    train_seeds: int
    """Models per (scenario, architecture) for basic and collision (paper profile: 3)."""
    lstm_scenarios: tuple[str, ...]
    scenarios: tuple[str, ...]
    """Scenarios trained and evaluated (generalisation follows its scenario)."""
    animate: bool
    chunk_runs: int
    sizes: tuple[int, ...] = (30, 35, 100, 1000)
    """Flock sizes of the basic-flocking size sweep (empty: none)."""
    data3d_runs: int = 400
    """3D CMPC training runs (paper: 20 agents, 400 runs of 400 control steps)."""
    data3d_time: float = 120.0
    fig5_runs: int = 20
    """Runs per controller and plant in Fig. 5 (at least 20 in the paper profile)."""
    fig5_time: float = 120.0
    lstm_epochs: int = 0
    """The LSTM's first-fit epochs (0: ``epochs``); an LSTM epoch costs ~5 DNN epochs."""
    lstm_dagger_epochs: int = 0
    """The LSTM's epochs per DAgger retraining (0: ``dagger_epochs``)."""
    lstm_dagger_rounds: int = 0
    """The LSTM's DAgger rounds (0: ``dagger_rounds``)."""

    def retraining(self, arch: str) -> tuple[int, int]:
        """``(DAgger rounds, epochs per retraining)`` of ``arch`` (the LSTM's own if set)."""
        if arch == "lstm":
            return (
                self.lstm_dagger_rounds or self.dagger_rounds,
                self.lstm_dagger_epochs or self.dagger_epochs,
            )
        return self.dagger_rounds, self.dagger_epochs


PROFILES = {
    "quick": Profile(
        name="quick",
        data_runs=10,
        data_time=60.0,
        eval_runs=10,
        eval_time=60.0,
        dnn_minutes=0.5,
        lstm_minutes=0.5,
        epochs=30,
        dagger_rounds=2,
        dagger_runs=4,
        dagger_epochs=10,
        train_seeds=1,
        lstm_scenarios=("basic", "collision"),
        scenarios=("basic", "collision", "obstacles", "predator"),
        animate=False,
        chunk_runs=10,
        sizes=(30, 35, 100, 1000),
        data3d_runs=10,
        data3d_time=30.0,
        fig5_runs=10,
        fig5_time=30.0,
    ),
    "paper": Profile(
        name="paper",
        data_runs=100,
        data_time=100.0,
        eval_runs=100,
        eval_time=100.0,
        dnn_minutes=15.0,
        lstm_minutes=30.0,
        epochs=60,
        # 20 rounds: collision DNN 17.7% over CMPC's diameter after 9 rounds, 9.5% after
        # 20 (docs/learning.md); kept rounds make a longer run an extension.
        dagger_rounds=20,
        dagger_runs=20,
        dagger_epochs=10,
        lstm_epochs=25,
        lstm_dagger_epochs=12,
        # The LSTMs improve more slowly: collision LSTM 13.1% over CMPC after 20 rounds,
        # 9.3% after 40; basic LSTM 11.5% after 40, 9.9% after 50 (docs/learning.md).
        lstm_dagger_rounds=50,
        train_seeds=3,
        lstm_scenarios=("basic", "collision", "obstacles", "predator"),
        scenarios=("basic", "collision", "obstacles", "predator"),
        animate=True,
        chunk_runs=10,
    ),
}


def _hash(spec: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def run_stage(
    folder: Path,
    spec: dict[str, Any],
    work: Callable[[Path], None],
    log: Callable[[str], None],
    resumable: tuple[str, ...] = (),
) -> bool:
    """Run ``work(folder)`` unless ``folder/stage.json`` records the same spec as done.

    A folder left by a stage with another spec is cleared first; one left by an
    interrupted stage with the same spec is kept, so generation and training resume.
    So is a folder whose spec differs only in the ``resumable`` keys (work that picks
    up what it finds, as DAgger's kept rounds when only their number changes).
    Returns True if the stage ran.
    """
    marker = folder / "stage.json"
    h = _hash(spec)
    base = _hash({k: v for k, v in spec.items() if k not in resumable})
    if marker.exists():
        done = json.loads(marker.read_text())
        if done.get("hash") == h:
            log(f"skip {folder.name}: done with the same config")
            return False
        if done.get("base") != base:
            shutil.rmtree(folder)
    started = folder / "stage-started.json"
    if started.exists() and json.loads(started.read_text()).get("base") != base:
        shutil.rmtree(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(started, {"hash": h, "base": base})
    t0 = time.perf_counter()
    work(folder)
    write_json(
        marker,
        {
            "hash": h,
            "base": base,
            "spec": spec,
            "seconds": time.perf_counter() - t0,
            "version": __version__,
        },
    )
    return True


def paper_config(name: str, config_dir: Path = CONFIG_DIR) -> RunConfig:
    """The config in ``config_dir/name`` (a ``configs/paper`` file); ConfigError if missing."""
    path = config_dir / name
    if not path.exists():
        raise ConfigError(f"missing paper config {str(path)!r}")
    return load_config(path)


def eval_config(key: str, profile: Profile, config_dir: Path = CONFIG_DIR) -> RunConfig:
    """The evaluation config of ``key`` from its TOML file, scaled by ``profile``."""
    cfg = paper_config(EVALUATIONS[key][0], config_dir)
    return dataclasses.replace(cfg, runs=profile.eval_runs, time=profile.eval_time)


def model_names(profile: Profile, scenario: str) -> list[tuple[str, str, int]]:
    """(folder name, arch, training seed) of every model trained for ``scenario``."""
    seeds = profile.train_seeds if scenario in ("basic", "collision") else 1
    out = []
    for arch in ("dnn", "lstm"):
        if arch == "lstm" and scenario not in profile.lstm_scenarios:
            continue
        for s in range(seeds):
            suffix = f"-s{s}" if seeds > 1 else ""
            out.append((f"{scenario}-{arch}{suffix}", arch, s))
    return out


def reproduce(
    profile_name: str,
    out: str | Path,
    *,
    config_dir: Path = CONFIG_DIR,
    log: Callable[[str], None] | None = None,
    only: tuple[str, ...] = (),
    train_seeds: int | None = None,
    workers: int = 1,
) -> Path:
    """Run the chain of ``profile_name`` into ``out``; return the report's path.

    ``only`` restricts the evaluations (keys of :data:`EVALUATIONS`, and ``fig5``
    for Section V), e.g. ``("basic", "collision")``; ``train_seeds`` overrides the
    profile's models per (scenario, architecture); ``workers`` local processes
    generate the data (the stores are identical for any number).
    """

    if profile_name not in PROFILES:
        raise ConfigError(f"unknown profile {profile_name!r} (known: {', '.join(PROFILES)})")
    profile = PROFILES[profile_name]
    if train_seeds is not None:
        if train_seeds < 1:
            raise ConfigError(f"train seeds must be at least 1, got {train_seeds}")
        profile = dataclasses.replace(profile, train_seeds=train_seeds)
    if workers < 1:
        raise ConfigError(f"workers must be at least 1, got {workers}")
    root = Path(out)
    say = log or (lambda msg: print(msg, file=sys.stderr))
    keys = [k for k in EVALUATIONS if EVALUATIONS[k][1] in profile.scenarios]
    fig5 = True
    if only:
        unknown = set(only) - set(EVALUATIONS) - {"fig5"}
        if unknown:
            raise ConfigError(f"unknown evaluation(s) {sorted(unknown)}")
        keys = [k for k in keys if k in only]
        fig5 = "fig5" in only
    scenarios = sorted({EVALUATIONS[k][1] for k in keys}, key=profile.scenarios.index)
    timings: list[dict[str, Any]] = []

    models: dict[str, list[Path]] = {}
    for scen in scenarios:
        data_cfg = dataclasses.replace(
            eval_config(scen, profile, config_dir), runs=profile.data_runs, time=profile.data_time
        )
        models[scen] = _data_and_models(
            root, scen, data_cfg, model_names(profile, scen), profile, workers, say
        )

    evals: dict[str, Path] = {}
    for key in keys:
        cfg = eval_config(key, profile, config_dir)
        scen = EVALUATIONS[key][1]
        specs = ["cmpc", "dmpc", "reynolds"] + [f"dnc:{m}" for m in models[scen]]
        folder = root / "eval" / key
        labels = [c.label for c in parse_controllers(",".join(specs))]
        say(f"== evaluate {key}: {', '.join(labels)}")
        spec = {
            "stage": "eval",
            "config": to_dict(cfg),
            "controllers": specs,
            "models": [_model_hash(m) for m in models[scen]],
            "animate": profile.animate,
        }
        run_stage(
            folder,
            spec,
            lambda f, c=cfg, s=specs: evaluate(
                c, parse_controllers(",".join(s)), f, animate_run=0 if profile.animate else None
            ),
            say,
        )
        evals[key] = folder
        if key in ("basic", "collision"):
            rows = json.loads((folder / "evaluation.json").read_text())["rows"]
            timings += [
                {"label": f"{label} ({key})", "step_ms": r["step_ms"]} for label, r in rows.items()
            ]
    if fig5:
        evals["fig5"] = _fig5(root, profile, config_dir, workers, say)
    sizes_rows = None
    if "basic" in keys and profile.sizes:
        cfg = dataclasses.replace(
            eval_config("basic", profile, config_dir), runs=min(profile.eval_runs, 10)
        )
        specs = ["cmpc", "dmpc", "reynolds"] + [f"dnc:{m}" for m in models["basic"]]
        folder = root / "eval" / "sizes"
        say(f"== flock sizes {', '.join(map(str, profile.sizes))}: basic")
        run_stage(
            folder,
            {
                "stage": "sizes",
                "config": to_dict(cfg),
                "sizes": list(profile.sizes),
                "controllers": specs,
                "models": [_model_hash(m) for m in models["basic"]],
            },
            lambda f, c=cfg, s=specs: size_sweep(
                c, parse_controllers(",".join(s)), profile.sizes, f
            ),
            say,
        )
        sizes_rows = json.loads((folder / "sizes.json").read_text())["rows"]
    lstm_rounds, lstm_epochs = profile.retraining("lstm")
    notes = [
        f"profile {profile.name}: training data {profile.data_runs} runs x "
        f"{profile.data_time:g} time units per scenario (seed {TRAIN_SEED}); evaluation "
        f"{profile.eval_runs} runs x {profile.eval_time:g} time units per controller (seed 0); "
        f"DNN budget {profile.dnn_minutes:g} min, LSTM {profile.lstm_minutes:g} min per fit; "
        f"Adam lr 1e-3 with cosine decay, {profile.epochs} epochs, then "
        f"{profile.dagger_rounds} DAgger rounds of {profile.dagger_runs} learner-flown "
        f"flocks labelled by CMPC ({profile.dagger_epochs} epochs each; LSTM "
        f"{lstm_rounds} rounds, {lstm_epochs} epochs each).",
        "Step times: median wall-clock ms of one jitted control step for one flock on this "
        "machine; the paper's are mean CPU ms on theirs.",
    ]
    return write_report(
        root,
        evals,
        profile=profile.name,
        notes=notes,
        timing_rows=timings,
        sizes_rows=sizes_rows,
    )


def _model_hash(model: Path) -> str:
    meta = model / "model.json"
    return hashlib.sha256(meta.read_bytes()).hexdigest() if meta.exists() else ""


def _fig5(
    root: Path, profile: Profile, config_dir: Path, workers: int, say: Callable[[str], None]
) -> Path:
    """Section V: 3D data and DNN, then CMPC and the DNC on point masses and quadrotors."""

    base = paper_config("fig5_quadrotor.toml", config_dir)
    data_cfg = dataclasses.replace(base, runs=profile.data3d_runs, time=profile.data3d_time)
    (model,) = _data_and_models(
        root, "basic3d", data_cfg, [("basic3d-dnn", "dnn", 0)], profile, workers, say
    )
    cfg = dataclasses.replace(base, runs=profile.fig5_runs, time=profile.fig5_time)
    specs = ["cmpc", f"dnc:{model}"]
    folder = root / "eval" / "fig5"
    say("== Fig. 5: cmpc and dnc-basic3d-dnn on point masses and quadrotors")
    run_stage(
        folder,
        {
            "stage": "fig5",
            "config": to_dict(cfg),
            "controllers": specs,
            "model": _model_hash(model),
        },
        lambda f: compare_plants(cfg, parse_controllers(",".join(specs)), f),
        say,
    )
    return folder


def _data_and_models(
    root: Path,
    scen: str,
    data_cfg: RunConfig,
    names: list[tuple[str, str, int]],
    profile: Profile,
    workers: int,
    say: Callable[[str], None],
) -> list[Path]:
    """Stages ``data/SCEN`` (CMPC on the training seed) and ``models/NAME``; model paths."""

    data_cfg = dataclasses.replace(data_cfg, controller="cmpc", seed=TRAIN_SEED, first_run=0)
    data_dir = root / "data" / scen
    say(f"== data {scen}: {data_cfg.runs} CMPC runs x {data_cfg.time:g} time units")
    run_stage(
        data_dir,
        {"stage": "data", "config": to_dict(data_cfg), "chunk_runs": profile.chunk_runs},
        lambda folder: generate(
            data_cfg, folder / "store", chunk_runs=profile.chunk_runs, workers=workers
        ),
        say,
    )
    paths = []
    for name, arch, seed in names:
        lstm = arch == "lstm"
        minutes = profile.lstm_minutes if lstm else profile.dnn_minutes
        tcfg = TrainConfig(
            arch=arch,
            seed=seed,
            budget_minutes=minutes,
            lr=1e-3,
            lr_schedule="cosine",
            epochs=(lstm and profile.lstm_epochs) or profile.epochs,
        )
        rounds, retrain_epochs = profile.retraining(arch)

        def train_work(
            folder: Path, t: TrainConfig = tcfg, re: int = retrain_epochs, k: int = rounds
        ) -> None:
            ds = open_dataset(data_dir / "store")
            model = fit(ds.features, ds.labels, ds.meta, t, folder / "model")
            if k:
                dagger(
                    model,
                    ds,
                    t,
                    folder / "model",
                    rounds=k,
                    runs=profile.dagger_runs,
                    epochs=re,
                )

        say(f"== train {name}: {arch}, {minutes:g} min budget per fit")
        mdir = root / "models" / name
        run_stage(
            mdir,
            {
                "stage": "train",
                "train": dataclasses.asdict(tcfg),
                "dagger": [profile.dagger_runs, retrain_epochs],
                "dagger_rounds": rounds,
                # The LSTM's minibatch became batch // window windows (was: batch windows).
                **({"minibatch": "samples"} if lstm else {}),
                "data": _hash({"c": to_dict(data_cfg)}),
            },
            train_work,
            say,
            # Kept DAgger rounds are reused when only their number changes.
            resumable=("dagger_rounds",),
        )
        paths.append(mdir / "model")
    return paths
