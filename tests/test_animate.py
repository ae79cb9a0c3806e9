"""Tests for neuroflock.viz.animate (GIF / MP4 / PNG output on a tiny synthetic run)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from neuroflock.core.trajectory import Trajectory
from neuroflock.viz.animate import Video, animate, frame_steps, snapshot

B, N, D, ETA, K = 2, 5, 2, 3, 6
S = K * ETA  # 18 time steps, 19 states
DT = 0.1


def _trajectory(d: int = D) -> Trajectory:
    """Five agents circling counter-clockwise about (10, 0), a chasing predator, 3 obstacles."""
    t = np.arange(S + 1) * DT
    phase = np.linspace(0.0, 1.0, N)
    ang = 0.5 * t[:, None] + phase[None, :]  # (S+1, n) rad; angular speed 0.5 rad / time
    radius = 8.0
    pos2 = np.stack([10 + radius * np.cos(ang), radius * np.sin(ang)], axis=-1)
    vel2 = 0.5 * radius * np.stack([-np.sin(ang), np.cos(ang)], axis=-1)
    pos = np.zeros((B, S + 1, N, d))
    vel = np.zeros((B, S + 1, N, d))
    pos[..., :2] = pos2
    vel[..., :2] = vel2
    pos[1] += 5.0  # second run shifted, so the runs differ
    pred = np.stack([2 * t, np.zeros_like(t)], axis=-1)[None, :, None, :]
    pred_pos = np.zeros((B, S + 1, 1, d))
    pred_pos[..., :2] = pred
    pred_vel = np.zeros((B, S + 1, 1, d))
    pred_vel[..., 0] = 2.0
    obstacles = np.array(
        [
            [0.0, 10.0, 0.0, 2.0, 0.0, 0.0],  # circle of radius 2 at the circling centre
            [1.0, 22.0, 4.0, 3.0, 1.0, 0.6],  # 6 x 2 rectangle turned 0.6 rad
            [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0],  # padding: must be skipped
        ]
    )
    return Trajectory(
        pos=pos,
        vel=vel,
        acc=np.zeros((B, K, N, d)),
        pred_pos=pred_pos,
        pred_vel=pred_vel,
        obstacles=np.broadcast_to(obstacles, (B, 3, 6)).copy(),
        target=np.tile(np.r_[25.0, 12.0, np.zeros(d - 2)], (B, 1)),
        dt=DT,
        eta=ETA,
    )


@pytest.fixture(scope="module")
def traj() -> Trajectory:
    return _trajectory()


def test_frame_steps_default_and_cap() -> None:
    assert frame_steps(S, ETA).tolist() == [0, 3, 6, 9, 12, 15, 18]
    assert frame_steps(S, ETA, stride=4).tolist() == [0, 4, 8, 12, 16]
    # A long run keeps strides on control steps and stays within the frame budget.
    long = frame_steps(3 * 5000, 3)
    assert len(long) <= 400
    assert len(long) > 300
    assert np.all(long % 3 == 0)
    with pytest.raises(ValueError, match="stride"):
        frame_steps(S, ETA, stride=0)


def test_gif_frames_and_no_temp_file(traj: Trajectory, tmp_path: Path) -> None:
    out = animate(
        traj, 1, tmp_path / "run.gif", has_target=True, progress=False, video=Video(dpi=40)
    )
    assert out == tmp_path / "run.gif"
    assert out.stat().st_size > 0
    with Image.open(out) as im:
        assert im.n_frames == S // ETA + 1  # one frame per control step, 0..K
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.gif"]
    # An explicit stride sets the frame count.
    out2 = animate(
        traj, 0, tmp_path / "s.gif", has_target=False, video=Video(stride=4, dpi=40), progress=False
    )
    with Image.open(out2) as im:
        assert im.n_frames == 5


def test_mp4_is_iso_media(traj: Trajectory, tmp_path: Path) -> None:
    out = animate(
        traj, 0, tmp_path / "run.mp4", has_target=True, progress=False, video=Video(dpi=40)
    )
    data = out.read_bytes()
    assert len(data) > 100
    assert data[4:8] == b"ftyp"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.mp4"]


def test_bad_arguments_raise(traj: Trajectory, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        animate(traj, 0, tmp_path / "run.avi", has_target=True, progress=False)
    with pytest.raises(ValueError, match="out of range"):
        animate(traj, B, tmp_path / "run.gif", has_target=True, progress=False)
    with pytest.raises(ValueError, match="out of range"):
        animate(traj, -1, tmp_path / "run.gif", has_target=True, progress=False)
    with pytest.raises(ValueError, match="out of range"):
        snapshot(traj, 0, tmp_path / "a.png", has_target=True, step=S + 1)
    with pytest.raises(ValueError, match=r"\.png"):
        snapshot(traj, 0, tmp_path / "a.jpg", has_target=True)
    assert list(tmp_path.iterdir()) == []


def test_failed_render_leaves_no_temp_file(
    traj: Trajectory, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import neuroflock.viz.animate as mod

    def boom(self: object, i: int) -> None:
        raise RuntimeError("draw failed")

    monkeypatch.setattr(mod._Renderer, "draw", boom)
    with pytest.raises(RuntimeError, match="draw failed"):
        animate(traj, 0, tmp_path / "run.gif", has_target=True, progress=False, video=Video(dpi=40))
    assert list(tmp_path.iterdir()) == []


def _agent_pixel_darkness(png: Path) -> tuple[float, np.ndarray]:
    img = np.asarray(Image.open(png).convert("RGB"), dtype=float)
    return float(img.std()), img


def test_snapshot_not_blank_and_shows_agents(traj: Trajectory, tmp_path: Path) -> None:
    out = snapshot(traj, 0, tmp_path / "snap.png", has_target=True)
    std, img = _agent_pixel_darkness(out)
    assert std > 0
    # Agents are drawn in matplotlib's tab:blue (31, 119, 180); some pixels must be bluish.
    blue = (img[..., 2] > 150) & (img[..., 0] < 90) & (img[..., 1] > 80) & (img[..., 1] < 160)
    assert blue.sum() > 20
    # The predator is red and there is a grey obstacle fill (0.65 -> 166).
    red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() > 5
    grey = np.all(np.abs(img - 166) < 6, axis=-1)
    assert grey.sum() > 50


def test_three_d_is_projected(tmp_path: Path) -> None:
    traj3 = _trajectory(d=3)
    out = snapshot(traj3, 1, tmp_path / "snap3.png", has_target=True, step=0, title="3d")
    assert Image.open(out).size == (600, 600)
