"""Render a closed-loop run as a GIF / MP4 animation or a single PNG frame.

Every frame shows, for one run of a :class:`~neuroflock.simulation.Trajectory`:

- the agents as small triangles pointing along their velocity (heading), with short
  fading trails over the previous frames;
- the obstacles (grey circles and rotated rectangles), the target (a star, when the
  scenario has one) and the predator (a red dot with its own trail, when P = 1);
- the time ``t = k * dt`` of time step k in the title.

The view is a square window that follows the flock: its centre is a moving average of
the flock centroid and its half side covers every agent plus a margin, widened to take
in obstacles, the target and the predator when they come near. The half side is a
moving average of a sliding maximum of the required half side, which is smooth and
still covers the flock at every frame (each averaged maximum is at least the current
requirement).

Three-dimensional runs (d = 3) are drawn as their x-y projection: positions, headings,
obstacles and target all lose their z coordinate.

Matplotlib is used through :class:`matplotlib.figure.Figure` on an Agg canvas, without
pyplot, so rendering touches no global figure state and needs no display.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.animation import FFMpegWriter, PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from neuroflock.core.progress import progress_bar
from neuroflock.core.trajectory import Trajectory
from neuroflock.scenarios.obstacles import bounding_radius

__all__ = ["MAX_FRAMES", "VIDEO_SUFFIXES", "animate", "frame_rgb", "frame_steps", "snapshot"]

VIDEO_SUFFIXES = (".gif", ".mp4")
"""Output suffixes :func:`animate` accepts."""
MAX_FRAMES = 400
"""Frame budget of the default stride: long runs skip control steps to stay under it."""

# View window, in length units of the scenarios (agents ~2 apart, flocks ~30 across).
_MIN_HALF = 5.0  # smallest half side, so a collapsed flock does not zoom in without bound
_MARGIN_FRAC = 0.15  # margin around the flock as a fraction of its half extent ...
_MIN_MARGIN = 3.0  # ... but at least this much, so edge agents' triangles stay inside
_NEAR_FACTOR = 1.5  # an item is "near" when within this many flock half sides of the centre
_ITEM_PAD = 1.0  # extra room kept around a near item
_SMOOTH_SECONDS = 0.5  # half width of the view smoothing window, in seconds of playback

# Glyph sizes as fractions of the window half side, so they keep their size on screen.
_TRI_LENGTH = 0.045
_TRI_WIDTH = 0.022

_AGENT_COLOR = "tab:blue"
_PREDATOR_COLOR = "red"
_TRAIL_ALPHA = 0.7  # alpha of the newest trail segment; older ones fade linearly to 0
_FIGSIZE = (6.0, 6.0)  # inches; 480 x 480 pixels at the default dpi (even, as H.264 needs)


def frame_steps(
    n_steps: int, eta: int, stride: int | None = None, max_frames: int = MAX_FRAMES
) -> np.ndarray:
    """Time-step indices of the frames of an animation.

    Args:
      n_steps: number of time steps S of the run (the trajectory holds S + 1 states).
      eta: time steps per control step.
      stride: time steps between frames. None means one frame per control step
        (``eta``), widened to a multiple of eta when that would give more than
        ``max_frames`` frames. An explicit stride is used as given.
      max_frames: frame budget of the default stride.
    Returns:
      Integer array ``(F,)`` = ``0, stride, 2*stride, ... <= S``; F = S // stride + 1.
    """
    if n_steps < 0:
        raise ValueError(f"n_steps must be >= 0, got {n_steps}")
    if eta < 1:
        raise ValueError(f"eta must be >= 1, got {eta}")
    if stride is None:
        control_steps = n_steps // eta
        # m control steps per frame gives control_steps // m + 1 <= max_frames frames.
        m = max(1, math.ceil(control_steps / max(1, max_frames - 1)))
        stride = eta * m
    elif stride < 1:
        raise ValueError(f"stride must be >= 1 time step, got {stride}")
    return np.arange(0, n_steps + 1, stride, dtype=np.int64)


# Scene: one run's data projected to the plane, sampled at the frames.


@dataclass(frozen=True)
class _Scene:
    """One run at the frames, in the x-y plane (F frames, n agents, P predators)."""

    steps: np.ndarray  # (F,) time-step index of each frame
    pos: np.ndarray  # (F, n, 2) length
    heading: np.ndarray  # (F, n, 2) unit vectors
    pred: np.ndarray  # (F, P, 2) length
    obstacles: np.ndarray  # (M', 6) valid rows only
    target: np.ndarray | None  # (2,) length, or None when not drawn
    centre: np.ndarray  # (F, 2) view centre, length
    half: np.ndarray  # (F,) view half side, length
    dt: float
    projected: bool  # True when d = 3 was projected onto x-y


def _check_run(traj: Trajectory, run: int) -> None:
    b = traj.pos.shape[0]
    if isinstance(run, bool) or not isinstance(run, int | np.integer):
        raise ValueError(f"run must be an integer index, got {run!r}")
    if not 0 <= run < b:
        raise ValueError(f"run {run} is out of range: the trajectory holds {b} runs (0..{b - 1})")


def _check_dim(traj: Trajectory) -> int:
    d = traj.pos.shape[-1]
    if d not in (2, 3):
        raise ValueError(f"can only draw d = 2 or d = 3 (x-y projection) runs, got d = {d}")
    return d


def _headings(vel: np.ndarray) -> np.ndarray:
    """Unit headings ``(F, n, 2)`` from planar velocities ``(F, n, 2)``.

    A (nearly) stopped agent keeps its last heading, so its triangle does not spin at
    random; before its first motion it points along +x.
    """
    speed = np.linalg.norm(vel, axis=-1, keepdims=True)
    moving = np.isfinite(speed) & (speed > 1e-9)
    unit = np.where(moving, vel / np.where(moving, speed, 1.0), np.nan)
    out = np.empty_like(unit)
    last = np.tile(np.array([1.0, 0.0]), (vel.shape[1], 1))
    for f in range(vel.shape[0]):
        last = np.where(moving[f], unit[f], last)
        out[f] = last
    return out


def _fill_missing(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Replace rows ``x[f]`` with ``ok[f]`` False by the nearest earlier (else later) good row."""
    idx = np.where(ok, np.arange(len(ok)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(ok))
    idx = np.where(idx < 0, first, idx)
    return x[idx]


def _moving_average(x: np.ndarray, h: int) -> np.ndarray:
    """Centred moving average over ``2h+1`` frames along axis 0, edges padded by repetition."""
    if h <= 0 or len(x) <= 1:
        return x.copy()
    pad = np.concatenate([np.repeat(x[:1], h, axis=0), x, np.repeat(x[-1:], h, axis=0)])
    c = np.cumsum(pad, axis=0)
    c = np.concatenate([np.zeros_like(c[:1]), c])
    w = 2 * h + 1
    return (c[w:] - c[:-w]) / w


def _sliding_max(x: np.ndarray, h: int) -> np.ndarray:
    """Centred maximum over ``2h+1`` frames of a 1-D array, edges padded by repetition."""
    if h <= 0 or len(x) <= 1:
        return x.copy()
    pad = np.concatenate([np.repeat(x[:1], h), x, np.repeat(x[-1:], h)])
    return np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1).max(axis=-1)


def _view(
    pos: np.ndarray,
    pred: np.ndarray,
    obstacles: np.ndarray,
    target: np.ndarray | None,
    h: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed square view window: centres ``(F, 2)`` and half sides ``(F,)`` (length).

    The window covers every finite agent position (plus margin) at every frame, and also
    obstacles, the target and the predator whose nearest point is within
    ``_NEAR_FACTOR`` flock half sides of the centre.
    """
    finite = np.isfinite(pos).all(axis=-1)  # (F, n)
    ok = finite.any(axis=-1)
    if not ok.any():
        raise ValueError("cannot draw: no agent position in the run is finite")
    masked = np.where(finite[..., None], pos, 0.0)
    centroid = masked.sum(axis=1) / np.maximum(finite.sum(axis=1), 1)[:, None]
    centre = _moving_average(_fill_missing(centroid, ok), h)

    # Chebyshev extents, because the window is a square.
    ext = np.abs(pos - centre[:, None, :]).max(axis=-1)
    flock = np.where(finite, ext, 0.0).max(axis=-1)
    need = np.maximum(flock + np.maximum(_MARGIN_FRAC * flock, _MIN_MARGIN), _MIN_HALF)

    # Items: (F, I, 2) points with (I,) radii; far/near edge distances from the centre.
    pts = [np.broadcast_to(obstacles[None, :, 1:3], (len(pos), len(obstacles), 2))]
    rad = [bounding_radius(obstacles)]
    if target is not None:
        pts.append(np.broadcast_to(target, (len(pos), 1, 2)))
        rad.append(np.zeros(1))
    pts.append(pred)
    rad.append(np.zeros(pred.shape[1]))
    item_pts = np.concatenate(pts, axis=1)
    item_rad = np.concatenate(rad)
    if item_pts.shape[1]:
        dist = np.abs(item_pts - centre[:, None, :]).max(axis=-1)  # (F, I)
        far = dist + item_rad + _ITEM_PAD
        near = np.isfinite(dist) & (dist - item_rad <= _NEAR_FACTOR * need[:, None])
        need = np.maximum(need, np.where(near, far, 0.0).max(axis=-1))

    # Average of a sliding max over the same window: smooth and >= need at every frame.
    half = _moving_average(_sliding_max(need, h), h)
    return centre, half


def _frame_states(traj: Trajectory, stride: int | None, max_frames: int) -> np.ndarray:
    """Indices of the held states shown as frames: :func:`frame_steps` for a full
    record; for a thinned one (``time_steps``), its states whose time step is a
    multiple of ``stride``, or (None) up to ``max_frames`` of them evenly."""
    if traj.time_steps is None:
        return frame_steps(traj.pos.shape[1] - 1, int(traj.eta), stride, max_frames)
    held = traj.steps()
    if stride is None:
        return frame_steps(len(held) - 1, 1, None, max_frames)
    if stride < 1:
        raise ValueError(f"stride must be >= 1 time step, got {stride}")
    return np.flatnonzero(held % stride == 0)


def _scene(traj: Trajectory, run: int, idx: np.ndarray, has_target: bool, smooth: int) -> _Scene:
    """The scene of run ``run`` at the held states ``idx`` (time steps ``steps()[idx]``)."""
    d = _check_dim(traj)
    steps = traj.steps()[idx]
    pos = np.asarray(traj.pos[run][idx][..., :2], dtype=float)
    vel = np.asarray(traj.vel[run][idx][..., :2], dtype=float)
    pred = np.asarray(traj.pred_pos[run][idx][..., :2], dtype=float)
    obs = np.asarray(traj.obstacles[run], dtype=float).reshape(-1, 6)
    obs = obs[np.isin(np.rint(obs[:, 0]), (0, 1)) & np.isfinite(obs).all(axis=-1)]
    target = np.asarray(traj.target[run][:2], dtype=float) if has_target else None
    centre, half = _view(pos, pred, obs, target, smooth)
    return _Scene(
        steps=steps,
        pos=pos,
        heading=_headings(vel),
        pred=pred,
        obstacles=obs,
        target=target,
        centre=centre,
        half=half,
        dt=float(traj.dt),
        projected=d == 3,
    )


# Drawing.


def _fading_colors(color: str, n_seg: int, n_lines: int) -> np.ndarray:
    """RGBA ``(n_seg * n_lines, 4)`` for segments ordered oldest first, ``n_lines`` each."""
    rgba = np.tile(np.array(to_rgba(color)), (n_seg, 1))
    rgba[:, 3] = _TRAIL_ALPHA * np.arange(1, n_seg + 1) / n_seg
    return np.repeat(rgba, n_lines, axis=0)


def _segments(pts: np.ndarray) -> np.ndarray:
    """Trail segments ``(L-1) * m`` x 2 x 2 from points ``(L, m, 2)``, oldest first."""
    return np.stack([pts[:-1], pts[1:]], axis=2).reshape(-1, 2, 2)


def _triangles(pos: np.ndarray, heading: np.ndarray, size: float) -> np.ndarray:
    """Triangle vertices ``(n, 3, 2)`` pointing along ``heading``; ``size`` = half side."""
    normal = np.stack([-heading[:, 1], heading[:, 0]], axis=-1)
    length, width = _TRI_LENGTH * size, _TRI_WIDTH * size
    # Centroid of the triangle on the agent: tip 2/3 of the length ahead, base 1/3 behind.
    tip = pos + (2.0 / 3.0) * length * heading
    base = pos - (1.0 / 3.0) * length * heading
    return np.stack([tip, base + width * normal, base - width * normal], axis=1)


def _time_format(dt: float) -> str:
    # Enough decimals to tell consecutive time steps apart (dt = 0.1 -> 1, 0.05 -> 2).
    if not (math.isfinite(dt) and dt > 0):
        return ".2f"
    return f".{max(1, math.ceil(-math.log10(dt) - 1e-9))}f"


class _Renderer:
    """A figure with the static scene and artists updated frame by frame."""

    def __init__(self, scene: _Scene, *, trail: int, title: str, dpi: int) -> None:
        self.scene = scene
        self.trail = trail
        self.title = title
        self.fmt = _time_format(scene.dt)
        self.fig = Figure(figsize=_FIGSIZE, dpi=dpi)
        FigureCanvasAgg(self.fig)
        self.fig.subplots_adjust(left=0.1, right=0.97, bottom=0.07, top=0.92)
        ax = self.ax = self.fig.add_subplot()
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, color="0.9", linewidth=0.6, zorder=0)
        ax.set_axisbelow(True)
        ax.set_xlabel("x")
        ax.set_ylabel("y")

        for kind, cx, cy, p1, p2, theta in scene.obstacles:
            style = {"facecolor": "0.65", "edgecolor": "0.35", "linewidth": 0.8, "zorder": 1}
            if round(kind) == 0:
                ax.add_patch(Circle((cx, cy), p1, **style))
            else:
                # Rectangle takes the unrotated lower-left corner and turns about the centre.
                ax.add_patch(
                    Rectangle(
                        (cx - p1, cy - p2),
                        2 * p1,
                        2 * p2,
                        angle=math.degrees(theta),
                        rotation_point="center",
                        **style,
                    )
                )
        if scene.target is not None:
            ax.plot(
                [scene.target[0]],
                [scene.target[1]],
                linestyle="none",
                marker="*",
                markersize=18,
                markerfacecolor="gold",
                markeredgecolor="k",
                markeredgewidth=0.8,
                zorder=3,
            )
        self.agent_trails = LineCollection([], linewidths=1.0, zorder=2)
        ax.add_collection(self.agent_trails)
        self.agents = PolyCollection(
            [], facecolors=_AGENT_COLOR, edgecolors="k", linewidths=0.4, zorder=4
        )
        ax.add_collection(self.agents)
        self.pred_trail = LineCollection([], linewidths=1.5, zorder=2)
        ax.add_collection(self.pred_trail)
        (self.pred_marker,) = ax.plot(
            [],
            [],
            linestyle="none",
            marker="o",
            markersize=8,
            markerfacecolor=_PREDATOR_COLOR,
            markeredgecolor="darkred",
            zorder=5,
        )

    def draw(self, i: int) -> None:
        """Update every moving artist to frame ``i``."""
        s = self.scene
        c, h = s.centre[i], float(s.half[i])
        self.ax.set_xlim(c[0] - h, c[0] + h)
        self.ax.set_ylim(c[1] - h, c[1] + h)
        self.agents.set_verts(_triangles(s.pos[i], s.heading[i], h))

        j0 = max(0, i - self.trail)
        n_seg = i - j0
        if n_seg > 0:
            self.agent_trails.set_segments(_segments(s.pos[j0 : i + 1]))
            self.agent_trails.set_color(_fading_colors(_AGENT_COLOR, n_seg, s.pos.shape[1]))
        else:
            self.agent_trails.set_segments([])
        if s.pred.shape[1]:
            self.pred_marker.set_data(s.pred[i, :, 0], s.pred[i, :, 1])
            if n_seg > 0:
                self.pred_trail.set_segments(_segments(s.pred[j0 : i + 1]))
                self.pred_trail.set_color(_fading_colors(_PREDATOR_COLOR, n_seg, s.pred.shape[1]))
            else:
                self.pred_trail.set_segments([])

        t = f"t = {s.steps[i] * s.dt:{self.fmt}}"
        parts = [p for p in (self.title, t, "(x-y projection)" if s.projected else "") if p]
        self.ax.set_title("   ".join(parts))


# Output.


def _atomic_write(out: Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a hidden temporary file next to ``out``, then move it into place.

    The temporary file keeps ``out``'s suffix (writers pick the format from it) and is
    removed if writing fails, so ``out`` is either the old file or the complete new one.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.{os.getpid()}.tmp{out.suffix}")
    try:
        write(tmp)
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return out


def animate(
    traj: Trajectory,
    run: int,
    out: str | Path,
    *,
    has_target: bool,
    fps: int = 20,
    stride: int | None = None,
    max_frames: int = MAX_FRAMES,
    trail: int = 15,
    title: str = "",
    progress: bool = True,
    dpi: int = 80,
) -> Path:
    """Render run ``run`` of ``traj`` as an animation file.

    Args:
      traj: trajectory batch (``pos``, ``vel`` ``(B, S+1, n, d)``, ``pred_pos``
        ``(B, S+1, P, d)``, ``obstacles`` ``(B, M, 6)``, ``target`` ``(B, d)``), d = 2 or
        d = 3 (drawn as its x-y projection).
      run: index of the run in the batch, ``0 <= run < B``.
      out: output path; ``.gif`` (Pillow) or ``.mp4`` (H.264 through the ffmpeg binary
        bundled with imageio-ffmpeg). Parent folders are created.
      has_target: draw the target as a star (only scenarios with a target have one).
      fps: frames per second of playback.
      stride: time steps between frames; None gives one frame per control step (eta),
        widened for long runs to at most :data:`MAX_FRAMES` frames (see
        :func:`frame_steps`). The animation has ``S // stride + 1`` frames.
      max_frames: frame budget of the default stride.
      trail: length of the fading trails, in frames.
      title: text shown before the time ``t = k * dt`` in each frame's title.
      progress: show a tqdm progress bar over frames on stderr.
      dpi: resolution; the figure is 6 x 6 inches (480 x 480 pixels at dpi 80).
    Returns:
      The output path. It is written atomically: a hidden temporary file in the same
      folder is renamed into place once complete, and deleted on failure.
    Raises:
      ValueError: for an unknown suffix, ``run`` out of range, d not in {2, 3} or bad
        ``fps`` / ``stride`` / ``trail`` / ``dpi``.
    """
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(
            f"unsupported animation suffix {out.suffix!r} for {str(out)!r}: use .gif or .mp4"
        )
    _check_run(traj, run)
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    if trail < 0:
        raise ValueError(f"trail must be >= 0 frames, got {trail}")
    if dpi < 1:
        raise ValueError(f"dpi must be >= 1, got {dpi}")
    idx = _frame_states(traj, stride, max_frames)
    scene = _scene(traj, run, idx, has_target, max(1, round(_SMOOTH_SECONDS * fps)))
    renderer = _Renderer(scene, trail=trail, title=title, dpi=dpi)

    def write(tmp: Path) -> None:
        rc: dict[str, str] = {}
        if suffix == ".mp4":
            # No system ffmpeg: point matplotlib at imageio-ffmpeg's static binary, scoped
            # to this call so global rcParams stay untouched.
            import imageio_ffmpeg

            rc["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
            writer = FFMpegWriter(fps=fps)
        else:
            writer = PillowWriter(fps=fps)
        # Not writer.saving(): its finish() also runs after an error, where Pillow then
        # fails on an empty frame list and hides the original exception.
        with matplotlib.rc_context({**rc, "savefig.bbox": None}):
            writer.setup(renderer.fig, str(tmp), dpi)
            try:
                with progress_bar(
                    total=len(idx),
                    desc=f"animate {out.name}",
                    unit="frame",
                    file=sys.stderr,
                    disable=not progress,
                ) as bar:
                    for i in range(len(idx)):
                        renderer.draw(i)
                        writer.grab_frame()
                        bar.update(1)
            except BaseException:
                # Still reap an ffmpeg subprocess; the partial file is deleted by the caller.
                with contextlib.suppress(Exception):
                    writer.finish()
                raise
            writer.finish()

    return _atomic_write(out, write)


def snapshot(
    traj: Trajectory,
    run: int,
    out_png: str | Path,
    *,
    has_target: bool,
    step: int = -1,
    trail: int = 15,
    title: str = "",
    dpi: int = 100,
) -> Path:
    """Write one frame of run ``run`` at time step ``step`` as a PNG.

    The frame looks like one of :func:`animate`'s: trails over the previous ``trail``
    control steps, and a view window smoothed over the run up to ``step``.

    Args:
      traj: trajectory batch (see :func:`animate`).
      run: index of the run in the batch, ``0 <= run < B``.
      out_png: output path ending in ``.png`` (written atomically, parents created).
      has_target: draw the target as a star.
      step: index of a held state in ``0..S`` (the time step of a full record); negative
        values count from the end (-1 = last).
      trail: trail length in control steps.
      title: text shown before ``t = step * dt``.
      dpi: resolution of the 6 x 6 inch figure.
    Returns:
      The output path.
    Raises:
      ValueError: for a suffix other than .png, ``run`` or ``step`` out of range, d not in
        {2, 3}, or bad ``trail`` / ``dpi``.
    """
    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise ValueError(f"snapshot writes PNG files: {str(out)!r} must end in .png")
    _check_run(traj, run)
    n_steps = traj.pos.shape[1] - 1
    if not -(n_steps + 1) <= step <= n_steps:
        raise ValueError(
            f"step {step} is out of range: the run has time steps 0..{n_steps} "
            f"(or -{n_steps + 1}..-1 from the end)"
        )
    if trail < 0:
        raise ValueError(f"trail must be >= 0, got {trail}")
    if dpi < 1:
        raise ValueError(f"dpi must be >= 1, got {dpi}")
    renderer = _frame(traj, run, step % (n_steps + 1), has_target, trail, title, dpi)
    return _atomic_write(out, lambda tmp: renderer.fig.savefig(tmp, format="png", dpi=dpi))


def _frame(
    traj: Trajectory, run: int, step: int, has_target: bool, trail: int, title: str, dpi: int
) -> _Renderer:
    """The renderer drawn at held state ``step`` (``0..S``), as :func:`snapshot` shows it."""
    eta = int(traj.eta)
    if traj.time_steps is None:
        # Frames at control-step spacing ending exactly on ``step``, as animate shows them.
        idx = np.arange(step % eta, step + 1, eta, dtype=np.int64)
    else:
        idx = np.arange(step + 1)  # a thinned record: its held states up to ``step``
    scene = _scene(traj, run, idx, has_target, max(1, round(_SMOOTH_SECONDS * 20)))
    renderer = _Renderer(scene, trail=trail, title=title, dpi=dpi)
    renderer.draw(len(idx) - 1)
    return renderer


def frame_rgb(
    traj: Trajectory, run: int, *, has_target: bool, trail: int = 15, title: str = "", dpi: int = 64
) -> np.ndarray:
    """The last state of run ``run`` drawn as :func:`snapshot` draws it: ``(H, W, 3)`` uint8
    (6 x 6 inches at ``dpi``), for an environment's ``render_mode="rgb_array"``."""
    _check_run(traj, run)
    renderer = _frame(traj, run, traj.pos.shape[1] - 1, has_target, trail, title, dpi)
    renderer.fig.canvas.draw()
    rgba = np.asarray(renderer.fig.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])
