"""The report's trajectory player: a few runs per controller stored in the page, drawn
by a small script (no network, no library).

For every evaluation folder, every controller's ``trajectories.npz`` gives its first
:data:`PLAYER_RUNS` runs (run i starts from the same initial state under every
controller of an evaluation). Each run is stored at its control steps (every m-th
when there are more than :data:`MAX_FRAMES`, and the last state), as:

- the positions of its agents and predators, ``(T, n + P, d)``, quantised to
  :data:`QUANTUM` length units relative to the run's bounding box (a coarser step
  where the box is wider than 65,535 quanta), second differences along time,
  zig-zag coded to 16 bits, split into low and high byte planes and deflated
  (:func:`encode_series`); the page's script inflates them itself, synchronously
  (a small inflate after zlib's ``puff.c``);
- its diameter and velocity-convergence curves at the same states, computed here from
  the stored float states (:mod:`neuroflock.spatial.metrics`), coded the same way at
  1/65,535 of each curve's range;
- its obstacles, target and the scenario's ``dmin``, ``dpred_min`` and target radius
  as plain numbers.

Runs of more than :data:`MAX_AGENTS` agents are left out. When the data would exceed
:data:`PLAYER_BYTES`, fewer runs per controller are kept,
then fewer frames (every second, fourth, ... control step). :func:`decode_series`
inverts the coding (what the page's script does), for tests and for anyone reading
the page's data back.

The script (``player.js`` beside this module) draws the flock to scale (agents as disks
of diameter ``dmin``, so two disks overlap exactly when the pair is closer than
``dmin``; those pairs are joined by a red segment), the obstacles, the target and the
predator (with its ``dpred_min`` circle), in a view that follows the flock at a fixed
scale for the whole run; 3D runs are drawn as their x-y projection (their close pairs
use the 3D distance). Beside it, the run's diameter and VC curves carry a cursor at the
current time. The player's root element publishes its state after each draw
(``data-eval``, ``data-controller``, ``data-run``, ``data-frame``, ``data-close-pairs``,
``data-scale`` in pixels per length unit, and hashes of both canvases' pixels), and a
fragment ``#player=EVAL/CONTROLLER/RUN/FRAME`` opens a run at a frame.
"""

from __future__ import annotations

import base64
import html
import json
import math
import zlib
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from neuroflock.core.errors import FileFormatError
from neuroflock.core.io import load_trajectory
from neuroflock.core.trajectory import Trajectory
from neuroflock.scenarios import get_scenario, scenario_names
from neuroflock.spatial.metrics import diameter, velocity_convergence

__all__ = [
    "MAX_AGENTS",
    "MAX_FRAMES",
    "PLAYER_BYTES",
    "PLAYER_CSS",
    "PLAYER_RUNS",
    "QUANTUM",
    "decode_series",
    "encode_series",
    "frame_indices",
    "player_data",
    "player_html",
    "player_page",
    "run_entry",
]

PLAYER_RUNS = 3
"""Runs per controller the player offers (runs 0, 1, ...), budget permitting."""
MAX_FRAMES = 400
"""Most frames stored per run: longer runs keep every m-th control step."""
MAX_AGENTS = 1000
"""Most agents per run the player draws (it tests every pair for ``dmin`` per frame)."""
QUANTUM = 0.01
"""Quantisation step of positions, in length units (agents are about 2 apart)."""
PLAYER_BYTES = 1_200_000
"""Budget of the player's embedded data (compact JSON), bytes: with the rest of the quick
profile's page (its figures and the robustness curves, 1.5 MB) the page stays under
3 MB (docs/results.md)."""
_LEVELS = 65535  # largest 16-bit code


def frame_indices(traj: Trajectory, max_frames: int = MAX_FRAMES) -> np.ndarray:
    """Indices into ``traj``'s held states of the player's frames: the control-step
    states held, every m-th so that there are at most ``max_frames`` (>= 2), and the
    final state always."""
    if max_frames < 2:
        raise ValueError(f"max_frames must be >= 2, got {max_frames}")
    steps = traj.steps()
    ctrl = np.flatnonzero(steps % traj.eta == 0)
    last = len(steps) - 1
    if len(ctrl) == 0 or ctrl[-1] != last:
        ctrl = np.append(ctrl, last)
    m = max(1, math.ceil((len(ctrl) - 1) / (max_frames - 1)))
    idx = ctrl[::m]
    return idx if idx[-1] == last else np.append(idx, last)


def encode_series(x: np.ndarray, step: float | None = None) -> dict[str, Any]:
    """Code ``x`` ``(T, m, d)`` (float, finite) in 16 bits per value, deflated, base64.

    Values are quantised to ``step`` (default: 1/65,535 of the range; a given step is
    widened when the range needs more than 65,535 of them) above ``lo``, the minimum
    of each of the ``d`` columns. Along time, second differences (the first state
    whole, the second as ``q1 - 2 q0``) are taken modulo 2^16, zig-zag coded (small
    magnitudes give small codes), laid out series by series (agent, then coordinate,
    then time), split into a low-byte and a high-byte plane and deflated.

    Returns ``{"lo": [d floats], "step": float, "data": base64 str}``; every decoded
    value lies within ``step / 2`` of ``x`` (plus float32 round-off).
    """
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3 or x.shape[0] < 1 or not np.all(np.isfinite(x)):
        raise ValueError(f"encode_series needs a finite (T, m, d) array, got {x.shape}")
    lo = x.min(axis=(0, 1)) if x.size else np.zeros(x.shape[2])
    span = float((x.max(axis=(0, 1)) - lo).max()) if x.size else 0.0
    fit = span / _LEVELS
    q_step = max(step or 0.0, fit) or 1.0
    q = np.clip(np.rint((x - lo) / q_step), 0, _LEVELS).astype(np.int64)
    series = q.transpose(1, 2, 0)  # (m, d, T): one time series after another
    r = np.diff(np.diff(series, axis=-1, prepend=0), axis=-1, prepend=0)
    w = (r + 32768) % 65536 - 32768  # the second difference modulo 2^16, signed
    z = ((w << 1) ^ (w >> 15)) & 0xFFFF
    flat = z.reshape(-1)
    planes = np.concatenate([flat & 0xFF, flat >> 8]).astype(np.uint8)
    data = base64.b64encode(zlib.compress(planes.tobytes(), 9)).decode("ascii")
    return {"lo": [float(v) for v in lo], "step": q_step, "data": data}


def decode_series(enc: Mapping[str, Any], frames: int, width: int) -> np.ndarray:
    """Invert :func:`encode_series`: ``(frames, width, d)`` float64 values."""
    lo = np.asarray(enc["lo"], dtype=np.float64)
    planes = np.frombuffer(zlib.decompress(base64.b64decode(enc["data"])), dtype=np.uint8)
    count = frames * width * len(lo)
    if planes.size != 2 * count:
        raise ValueError(f"coded data hold {planes.size // 2} values, expected {count}")
    z = planes[:count].astype(np.int64) | (planes[count:].astype(np.int64) << 8)
    w = (z >> 1) ^ -(z & 1)
    r = w.reshape(width, len(lo), frames)
    q = np.cumsum(np.cumsum(r, axis=-1), axis=-1) % 65536
    return lo + float(enc["step"]) * q.transpose(2, 0, 1)


def _steps_spec(steps: np.ndarray) -> dict[str, Any]:
    """The frames' time-step indices: a stride when uniform (the last may be closer)."""
    if len(steps) > 1:
        stride = int(steps[1] - steps[0])
        body = steps[:-1]
        if np.array_equal(body, np.arange(len(body)) * stride):
            return {"stride": stride, "last": int(steps[-1])}
    return {"list": [int(s) for s in steps]}


def _rounded(values: np.ndarray) -> list[Any]:
    return np.round(np.asarray(values, dtype=np.float64), 4).tolist()


def run_entry(
    traj: Trajectory, config: Mapping[str, Any], run: int, max_frames: int = MAX_FRAMES
) -> dict[str, Any]:
    """One run of ``traj`` as the player stores it (see the module docstring)."""
    idx = frame_indices(traj, max_frames)
    pos = traj.pos[run, idx]
    pred = traj.pred_pos[run, idx]
    n, p, d = pos.shape[1], pred.shape[1], pos.shape[2]
    scen = config.get("scenario") or {}
    obstacles = traj.obstacles[run]
    obstacles = obstacles[obstacles[:, 0] >= 0] if d == 2 else obstacles[:0]
    # A user's scenario is not imported on a file's word: without it, no target is drawn.
    name = str(scen.get("name", "basic"))
    has_target = name in scenario_names() and get_scenario(name).has_target
    return {
        "run": int(run),
        "n": int(n),
        "P": int(p),
        "d": int(d),
        "frames": len(idx),
        "dt": float(traj.dt),
        "steps": _steps_spec(traj.steps()[idx]),
        "dmin": float(scen.get("dmin", 2.0)),
        "dpred_min": float(scen.get("dpred_min", 4.0)),
        "target_radius": float(scen.get("target_radius", 5.0)),
        "target": _rounded(traj.target[run]) if has_target else None,
        "obstacles": [_rounded(row) for row in obstacles],
        "pos": encode_series(np.concatenate([pos, pred], axis=1), QUANTUM),
        "D": encode_series(diameter(pos)[:, None, None]),
        "VC": encode_series(velocity_convergence(traj.vel[run, idx])[:, None, None]),
    }


def _controller_runs(
    path: Path, runs: int, max_frames: int
) -> tuple[list[dict[str, Any]], str | None]:
    """The first ``runs`` runs of one trajectory file, or why there are none."""
    try:
        traj, config = load_trajectory(path)
    except FileFormatError as exc:
        return [], str(exc)
    agents = traj.pos.shape[2]
    if agents > MAX_AGENTS:
        return [], f"{path.parent.name}: {agents} agents, more than the player draws ({MAX_AGENTS})"
    count = min(runs, traj.pos.shape[0])
    return [run_entry(traj, config, r, max_frames) for r in range(count)], None


def _size(evals: Sequence[Mapping[str, Any]]) -> int:
    return len(json.dumps(evals, separators=(",", ":")))


def player_data(
    folders: Mapping[str, Path],
    labels: Mapping[str, Sequence[str]],
    *,
    runs: int = PLAYER_RUNS,
    budget: int = PLAYER_BYTES,
    max_frames: int = MAX_FRAMES,
) -> dict[str, Any]:
    """The player's data: ``{"evaluations": [{"key", "controllers": [{"label",
    "runs": [run_entry, ...]}]}], "skipped": [why, ...]}`` from each evaluation folder's
    ``LABEL/trajectories.npz`` (controllers without one are left out; a file that
    cannot be read, or of more than :data:`MAX_AGENTS` agents, is listed in
    ``skipped``).

    Keeps ``runs`` runs per controller when they fit in ``budget`` bytes, else fewer,
    then (one run each) fewer frames; ``budget`` is a bound on the returned data's
    compact JSON size unless a single frame pair per run exceeds it.
    """
    skipped: list[str] = []
    frames = max_frames
    keep = runs
    while True:
        evals: list[dict[str, Any]] = []
        for key, folder in folders.items():
            ctrls = []
            for label in labels.get(key, ()):
                path = Path(folder) / label / "trajectories.npz"
                if not path.is_file():
                    continue
                found, why = _controller_runs(path, keep, frames)
                if why is not None and why not in skipped:
                    skipped.append(why)
                if found:
                    ctrls.append({"label": label, "runs": found})
            if ctrls:
                evals.append({"key": key, "controllers": ctrls})
        if _size(evals) <= budget or frames <= 2:
            return {"evaluations": evals, "skipped": skipped, "runs": keep, "max_frames": frames}
        if keep > 1:
            keep -= 1
        else:
            frames = max(2, frames // 2)


PLAYER_CSS = """.player .pl-controls{margin:.4em 0;display:flex;flex-wrap:wrap;gap:.4em 1em;
align-items:center}.player canvas{border:1px solid #bbb;margin:2px;vertical-align:top;
max-width:100%}.player .pl-readout{font-family:monospace;font-size:90%;margin:.3em 0}
.player input[type=range]{width:260px}.player button{min-width:3em}"""


def _script() -> str:
    """The player's script (``player.js`` beside this module, package data)."""
    return resources.files("neuroflock.workflows").joinpath("player.js").read_text("utf-8")


def _select(ident: str, label: str, options: str = "") -> str:
    return f"<label>{label} <select id='{ident}'>{options}</select></label>"


def player_html(data: Mapping[str, Any]) -> str:
    """The player's markup, its data (as JSON in a script element) and its script.

    When ``data`` (:func:`player_data`) holds no run: the files it left out and why, or
    "" when there were none."""
    skipped = "".join(f"<li>{html.escape(s)}</li>" for s in data.get("skipped", ()))
    if not data.get("evaluations"):
        return f"<p>No run to play; left out:</p><ul>{skipped}</ul>" if skipped else ""
    speeds = "".join(
        f"<option value='{s}'{' selected' if s == 1 else ''}>{s}x</option>"
        for s in (0.25, 0.5, 1, 2, 4, 8)
    )
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    runs = data.get("runs", PLAYER_RUNS)
    return (
        "<div id='trajectory-player' class='player' tabindex='0' data-ready='0'>"
        "<div class='pl-controls'>"
        + _select("pl-eval", "evaluation")
        + _select("pl-ctrl", "controller")
        + _select("pl-run", "run")
        + "<button id='pl-back' title='one frame back'>&#9664;|</button>"
        "<button id='pl-play'>play</button>"
        "<button id='pl-step' title='one frame on'>|&#9654;</button>"
        "<input id='pl-scrub' type='range' min='0' max='0' value='0' aria-label='time'>"
        + _select("pl-speed", "speed", speeds)
        + "</div><p id='pl-readout' class='pl-readout'>loading</p>"
        "<canvas id='pl-scene' width='520' height='520'></canvas>"
        "<canvas id='pl-curves' width='520' height='520'></canvas>"
        f"<p>Runs 0 to {runs - 1} of each controller (run i starts from the same initial "
        "state under every controller), at its control steps"
        f"{'' if data.get('max_frames', MAX_FRAMES) >= MAX_FRAMES else ' (thinned)'}. Drawn "
        "to scale in a view that follows the flock: each agent is a disk of diameter dmin, "
        "so two disks overlap exactly when the pair is closer than dmin, and such pairs are "
        "joined in red; obstacles grey, the target green with its radius dashed, the "
        "predator red with its dpred_min circle dashed. Space plays and pauses, the arrow "
        "keys step.</p>" + (f"<ul>{skipped}</ul>" if skipped else "") + "</div>"
        f"<script type='application/json' id='player-data'>{blob}</script>"
        f"<script>{_script()}</script>"
    )


def player_page(data: Mapping[str, Any], title: str = "neuroflock trajectory player") -> str:
    """The player alone as a whole HTML page (for a screenshot, or to share one run)."""
    return (
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>body{{font-family:sans-serif;margin:1em;color:#222}}{PLAYER_CSS}</style>"
        f"</head><body>{player_html(data)}</body></html>"
    )
