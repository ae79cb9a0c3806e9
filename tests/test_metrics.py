"""Tests for neuroflock.spatial.metrics on hand-computed fixtures."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components
from scipy.spatial.distance import pdist, squareform

from neuroflock.spatial import metrics as mt
from neuroflock.spatial import pairs


def _traj(*states: list[list[float]]) -> np.ndarray:
    """Stack per-step agent coordinate lists into a (1, K+1, n, d) trajectory."""
    return np.asarray(states, dtype=np.float64)[None]


# ----------------------------------------------------------------------------------------
# Single-quantity helpers
# ----------------------------------------------------------------------------------------


def test_diameter_hand_computed() -> None:
    pos = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0], [1.0, 1.0]])
    assert mt.diameter(pos) == pytest.approx(5.0)
    pos3 = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [0.5, 0.5, 0.5]])
    assert mt.diameter(pos3) == pytest.approx(3.0)
    # Leading batch dims are preserved.
    batch = np.stack([pos, pos * 2.0])[None]
    np.testing.assert_allclose(mt.diameter(batch), [[5.0, 10.0]])


def test_velocity_convergence_hand_computed() -> None:
    vel = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 2.0], [0.0, -2.0]])
    # mean is 0; squared norms 1, 1, 4, 4 -> 10 / 4.
    assert mt.velocity_convergence(vel) == pytest.approx(2.5)
    # Shifting all velocities by a constant leaves VC unchanged; aligned velocities give 0.
    assert mt.velocity_convergence(vel + 7.0) == pytest.approx(2.5)
    assert mt.velocity_convergence(np.ones((5, 3))) == pytest.approx(0.0)


def test_components_hand_computed() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [20.0, 0.0], [21.0, 0.0]])
    assert mt.components(pos, 2.0) == 3
    assert mt.components(pos, 10.5) == 1
    # Edges need strictly less than r.
    assert mt.components(np.array([[0.0, 0.0], [2.0, 0.0]]), 2.0) == 2
    # Transitive chain: 0-1 and 1-2 close, 0-2 far -> one component.
    assert mt.components(np.array([[0.0, 0.0], [1.5, 0.0], [3.0, 0.0]]), 2.0) == 1


def test_component_labels_match_components() -> None:
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0], [20.0, 0.0], [21.0, 0.0]])
    lab = mt.component_labels(pos, 2.0)
    # Agents 0-1 and 3-4 share a label, 2 stands alone; as many labels as components.
    assert lab[0] == lab[1] and lab[3] == lab[4] and len({*lab.tolist()}) == 3
    assert sorted(set(lab.tolist())) == [0, 1, 2] == list(range(mt.components(pos, 2.0)))
    # Strictly closer than r, as components: a pair at exactly r is two components.
    pair = np.array([[0.0, 0.0], [2.0, 0.0]])
    assert mt.component_labels(pair, 2.0).tolist() in ([0, 1], [1, 0])
    # Beyond the dense path's size the counts agree too (a random 1,500-agent state).
    big = np.random.default_rng(0).uniform(0, 120, (1500, 2))
    assert mt.component_labels(big, 3.0).max() + 1 == mt.components(big, 3.0)
    with pytest.raises(ValueError, match="shape \\(n, d\\), n >= 1"):
        mt.component_labels(np.zeros((0, 2)), 1.0)


def _fragments_study():
    """``studies/fragments.py`` as a module (the studies are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / "fragments.py"
    spec = importlib.util.spec_from_file_location("fragments_study", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_fragments_packing_fill_of_lattices_and_voids() -> None:
    packing = _fragments_study().packing
    # A 40 x 40 hexagonal patch of spacing 3: fill 1 up to its boundary cells.
    i, j = np.meshgrid(np.arange(40.0), np.arange(40.0), indexing="ij")
    hexa = np.stack([3.0 * (i + 0.5 * (j % 2)), 3.0 * math.sqrt(3) / 2 * j], -1).reshape(-1, 2)
    spacing, fill = packing(hexa)
    assert spacing == pytest.approx(3.0) and 1.0 < fill < 1.06
    # The same patch with a hole of half its area: as tight, half as full.
    centre = hexa.mean(axis=0)
    keep = np.linalg.norm(hexa - centre, axis=1) > math.sqrt(0.5 * 117.0 * 101.3 / math.pi)
    spacing_h, fill_h = packing(hexa[keep])
    assert spacing_h == pytest.approx(3.0) and 0.5 < fill_h < 0.58
    # A face-centred cubic block of spacing 2 fills its hull in 3D.
    g = np.stack(np.meshgrid(*[np.arange(8.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    fcc = np.concatenate([g + o for o in ([0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5])])
    spacing3, fill3 = packing(fcc * 2.0 * math.sqrt(2))
    assert spacing3 == pytest.approx(2.0) and 1.0 < fill3 < 1.25


def test_final_stats_population_sd() -> None:
    mean, sd = mt.final_stats(np.array([1.0, 3.0]))
    assert (mean, sd) == (pytest.approx(2.0), pytest.approx(1.0))
    assert isinstance(mean, float)
    assert isinstance(sd, float)


def test_metrics_final_values_and_curves() -> None:
    p0 = [[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]]
    p1 = [[0.0, 0.0], [6.0, 0.0], [0.0, 8.0]]
    pos = np.concatenate([_traj(p0, p0), _traj(p0, p1)])  # final diameters 5 and 10
    vel = np.zeros_like(pos)
    vel[1, -1] = [[1.0, 0.0], [-1.0, 0.0], [0.0, 0.0]]  # VC = 2/3
    m = mt.compute_metrics(pos, vel)
    s = m.summary()
    assert s["final_diameter_mean"] == pytest.approx(7.5)
    assert s["final_diameter_sd"] == pytest.approx(2.5)
    assert s["final_vc_mean"] == pytest.approx(1.0 / 3.0)
    assert s["final_vc_sd"] == pytest.approx(1.0 / 3.0)
    assert m.curves["diameter"].shape == (2, 2)
    np.testing.assert_allclose(m.curves["diameter_mean"], [5.0, 7.5])
    np.testing.assert_allclose(m.curves["diameter_sd"], [0.0, 2.5])
    np.testing.assert_allclose(m.curves["time"], [0.0, 0.3])
    assert s["runs"] == 2
    assert s["control_steps"] == 1
    assert s["agents"] == 3


# ----------------------------------------------------------------------------------------
# Collisions
# ----------------------------------------------------------------------------------------


def test_ic_counts_states_once_and_ignores_initial_state() -> None:
    far = [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [30.0, 0.0]]
    k0 = [[0.0, 0.0], [0.5, 0.0], [20.0, 0.0], [30.0, 0.0]]  # collision at k = 0 only
    k2 = [[0.0, 0.0], [1.0, 0.0], [20.0, 0.0], [21.5, 0.0]]  # two colliding pairs
    pos = _traj(k0, far, k2)
    s = mt.compute_metrics(pos, np.zeros_like(pos), settings=mt.MetricSettings(dmin=2.0)).summary()
    assert s["ic_count"] == 1
    assert s["ic_pair_events"] == 2
    assert s["ic_rate"] == pytest.approx(1 / 2)
    # The 0.5 spacing at k = 0 is excluded from the minimum.
    assert s["min_distance"] == pytest.approx(1.0)


def test_ic_initial_only_not_counted_and_rate_over_batch() -> None:
    far = [[0.0, 0.0], [10.0, 0.0]]
    close = [[0.0, 0.0], [1.0, 0.0]]
    run0 = _traj(close, far, far, far, far)  # collision at k = 0 only
    run1 = _traj(far, close, far, far, far)  # one colliding state at k = 1
    pos = np.concatenate([run0, run1])
    m = mt.compute_metrics(pos, np.zeros_like(pos))
    s = m.summary()
    assert s["ic_count"] == 1
    assert s["ic_rate"] == pytest.approx(1 / (2 * 4))
    np.testing.assert_array_equal(m.per_run["ic_count"], [0, 1])
    s0 = mt.compute_metrics(run0, np.zeros_like(run0)).summary()
    assert s0["ic_count"] == 0
    assert s0["ic_rate"] == 0.0


def _obstacles() -> np.ndarray:
    """Circle r=1 at the origin; rectangle half sides (3, 1) at (20, 0) rotated 90 deg
    (so it spans x in [19, 21], y in [-3, 3]); one padding row."""
    return np.array(
        [
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [1.0, 20.0, 0.0, 3.0, 1.0, math.pi / 2],
            [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ]
    )


def test_obstacle_distances_known_values() -> None:
    agents = np.array([[2.5, 0.0], [20.0, 4.5], [23.5, 0.0], [20.0, 0.0], [22.0, 4.0]])
    dist = mt._obstacle_distances(agents, _obstacles())
    assert dist.shape == (5, 3)
    np.testing.assert_allclose(dist[0, 0], 1.5)
    # Rectangle: top edge at y = 3, side at x = 21 (would be 23 without the rotation),
    # inside by 1 to the nearest side, corner (21, 3) at sqrt(2).
    np.testing.assert_allclose(dist[1:, 1], [1.5, 2.5, -1.0, math.sqrt(2.0)])
    assert np.all(np.isinf(dist[:, 2]))
    # CCW rotation: a (2, 0.5) half-side bar at +30 deg has its end 1 short of a point at
    # distance 3 along +30 deg (a clockwise rotation would give about 2.1).
    bar = np.array([[1.0, 0.0, 0.0, 2.0, 0.5, math.pi / 6]])
    tip = 3.0 * np.array([[math.cos(math.pi / 6), math.sin(math.pi / 6)]])
    assert mt._obstacle_distances(tip, bar)[0, 0] == pytest.approx(1.0)
    # A unit square rotated 45 deg has a vertex at (sqrt 2, 0).
    diamond = np.array([[1.0, 0.0, 0.0, 1.0, 1.0, math.pi / 4]])
    assert mt._obstacle_distances(np.array([[2.0, 0.0]]), diamond)[0, 0] == pytest.approx(
        2.0 - math.sqrt(2.0)
    )


def test_obstacle_collisions_counted() -> None:
    inside_all = [[0.0, 0.0]] * 4  # all inside the circle at k = 0: not counted
    k1 = [[2.5, 0.0], [20.0, 4.5], [23.5, 0.0], [20.0, 0.0]]  # 3 colliding (agent, obstacle)
    k2 = [[50.0, 0.0], [60.0, 0.0], [70.0, 0.0], [80.0, 0.0]]
    pos = _traj(inside_all, k1, k2)
    s = mt.compute_metrics(pos, np.zeros_like(pos), obstacles=_obstacles()[None]).summary()
    assert s["oc_count"] == 1
    assert s["oc_pair_events"] == 3
    assert s["oc_rate"] == pytest.approx(1 / 2)
    assert s["min_obstacle_distance"] == pytest.approx(-1.0)


def test_predator_collisions_counted() -> None:
    k0 = [[0.5, 0.0], [10.0, 0.0], [20.0, 0.0]]  # at k = 0 only: not counted
    k1 = [[3.0, 0.0], [0.0, 3.5], [10.0, 0.0]]
    k2 = [[5.0, 0.0], [10.0, 0.0], [20.0, 0.0]]
    pos = _traj(k0, k1, k2)
    pred = np.zeros((1, 3, 1, 2))
    s = mt.compute_metrics(
        pos, np.zeros_like(pos), pred_pos=pred, settings=mt.MetricSettings(dpred_min=4.0)
    ).summary()
    assert s["pc_count"] == 1
    assert s["pc_pair_events"] == 2
    assert s["pc_rate"] == pytest.approx(1 / 2)
    assert s["min_predator_distance"] == pytest.approx(3.0)


def test_absent_features_summary_is_json_clean() -> None:
    pos = _traj([[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]])
    s = mt.compute_metrics(
        pos, np.zeros_like(pos), pred_pos=np.zeros((1, 2, 0, 2)), obstacles=np.zeros((1, 0, 6))
    ).summary()
    for key in ("oc", "pc"):
        assert s[f"{key}_count"] == 0
        assert s[f"{key}_rate"] == 0.0
        assert s[f"{key}_pair_events"] == 0
    for key in (
        "min_obstacle_distance",
        "min_predator_distance",
        "target_arrived_fraction",
        "target_arrival_time_mean",
    ):
        assert s[key] is None
    assert s["components_final_mean"] == pytest.approx(2.0)
    json.dumps(s, allow_nan=False)
    assert all(type(v) in (int, float, type(None)) for v in s.values())


# ----------------------------------------------------------------------------------------
# Target arrival
# ----------------------------------------------------------------------------------------


def test_target_arrival_time_straight_line() -> None:
    K = 20
    steps = np.arange(K + 1, dtype=np.float64)
    offsets = np.array([[-0.5, 0.0], [0.5, 0.0]])  # centroid = (x, 0)
    toward = np.zeros((K + 1, 2, 2))
    toward[:, :, 0] = steps[:, None]  # one length unit per control step, +x
    away = toward.copy()
    away[:, :, 0] *= -1.0
    pos = np.stack([toward, away]) + offsets
    target = np.array([[20.0, 0.0], [20.0, 0.0]])
    m = mt.compute_metrics(
        pos,
        np.zeros_like(pos),
        target=target,
        settings=mt.MetricSettings(target_radius=5.0, control_dt=0.3),
    )
    # Distance 20 - k <= 5 first at k = 15 -> t = 4.5; the second run never arrives.
    assert m.per_run["arrival_time"][0] == pytest.approx(4.5)
    assert np.isnan(m.per_run["arrival_time"][1])
    s = m.summary()
    assert s["target_arrived_fraction"] == pytest.approx(0.5)
    assert s["target_arrival_time_mean"] == pytest.approx(4.5)


# ----------------------------------------------------------------------------------------
# Large-n scipy path vs brute force
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [2, 3])
def test_large_n_path_matches_brute_force(d: int) -> None:
    rng = np.random.default_rng(d)
    n, T, r, dmin = 300, 3, 6.0, 2.0
    assert n > pairs.BRUTE_FORCE_MAX_AGENTS
    pos = rng.uniform(0.0, 60.0, size=(1, T, n, d))
    m = mt.compute_metrics(
        pos, np.zeros_like(pos), settings=mt.MetricSettings(r=r, dmin=dmin, curve_stride=1)
    )
    brute = pairs._pairwise_small(pos, dmin, r)

    ref_diam, ref_min, ref_ic, ref_comp = [], [], [], []
    for p in pos[0]:
        dist = pdist(p)
        ref_diam.append(dist.max())
        ref_min.append(dist.min())
        ref_ic.append(int((dist < dmin).sum()))
        ref_comp.append(connected_components(squareform(dist) < r, directed=False)[0])

    np.testing.assert_allclose(m.curves["diameter"][0], ref_diam)
    np.testing.assert_allclose(brute["diameter"][0], ref_diam)
    np.testing.assert_allclose(mt.diameter(pos)[0], ref_diam)
    assert m.summary()["min_distance"] == pytest.approx(min(ref_min[1:]))
    np.testing.assert_allclose(brute["min_d"][0], ref_min)
    np.testing.assert_array_equal(m.curves["components"][0], ref_comp)
    np.testing.assert_array_equal(brute["components"][0], ref_comp)
    assert mt.components(pos[0, -1], r) == ref_comp[-1]
    assert m.summary()["ic_pair_events"] == sum(ref_ic[1:])
    np.testing.assert_array_equal(brute["ic_pairs"][0], ref_ic)
    # Fixture sanity: the graph is genuinely fragmented and has collisions.
    assert max(ref_comp) > 1
    assert sum(ref_ic) > 0


def test_large_n_thresholds_are_strict() -> None:
    # 20 x 15 lattice with spacing exactly dmin = r = 2: no pair is strictly closer.
    grid = np.stack(np.meshgrid(np.arange(20.0), np.arange(15.0)), axis=-1).reshape(-1, 2)
    pos = np.broadcast_to(2.0 * grid, (1, 2, 300, 2)).copy()
    s = mt.compute_metrics(
        pos, np.zeros_like(pos), settings=mt.MetricSettings(dmin=2.0, r=2.0)
    ).summary()
    assert s["ic_count"] == 0
    assert s["min_distance"] == pytest.approx(2.0)
    assert s["components_final_mean"] == 300
    assert mt.components(pos[0, 0], 2.0001) == 1


def test_large_n_diameter_degenerate_hull() -> None:
    x = np.random.default_rng(0).uniform(-5.0, 5.0, size=300)
    collinear = np.stack([x, 2.0 * x], axis=-1)  # QhullError: no 2D hull
    assert mt.diameter(collinear) == pytest.approx(pdist(collinear).max())


def test_large_n_curve_stride_subsamples() -> None:
    rng = np.random.default_rng(1)
    pos = rng.uniform(0.0, 60.0, size=(1, 6, 300, 2))
    m = mt.compute_metrics(pos, np.zeros_like(pos), settings=mt.MetricSettings(curve_stride=4))
    evaluated = ~np.isnan(m.curves["diameter"][0])
    np.testing.assert_array_equal(evaluated, [True, False, False, False, True, True])
    assert m.summary()["final_diameter_mean"] == pytest.approx(pdist(pos[0, -1]).max())


# ----------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("pos_shape", "vel_shape", "kwargs"),
    [
        ((2, 5, 3), (2, 5, 3), {}),  # missing batch dim
        ((1, 2, 5, 3), (1, 2, 5, 2), {}),  # vel mismatch
        ((1, 2, 5, 4), (1, 2, 5, 4), {}),  # d = 4
        ((1, 1, 5, 2), (1, 1, 5, 2), {}),  # K = 0
        ((1, 2, 5, 2), (1, 2, 5, 2), {"pred_pos": np.zeros((1, 3, 1, 2))}),
        ((1, 2, 5, 2), (1, 2, 5, 2), {"obstacles": np.zeros((1, 2, 5))}),
        ((1, 2, 5, 2), (1, 2, 5, 2), {"obstacles": np.zeros((2, 2, 6))}),
        ((1, 2, 5, 3), (1, 2, 5, 3), {"obstacles": np.zeros((1, 1, 6))}),  # 3D obstacles
        ((1, 2, 5, 2), (1, 2, 5, 2), {"target": np.zeros((1, 3))}),
    ],
)
def test_invalid_shapes_raise(
    pos_shape: tuple[int, ...], vel_shape: tuple[int, ...], kwargs: dict[str, np.ndarray]
) -> None:
    pos = np.arange(math.prod(pos_shape), dtype=np.float64).reshape(pos_shape)
    with pytest.raises(ValueError):
        mt.compute_metrics(pos, np.zeros(vel_shape), **kwargs)


@pytest.mark.parametrize("name", ["dmin", "dpred_min", "r", "target_radius", "control_dt"])
def test_bad_thresholds_raise_naming_the_setting(name: str) -> None:
    pos = _traj([[0.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [10.0, 0.0]])
    bad = mt.MetricSettings(**{name: -1.0})
    with pytest.raises(
        ValueError, match=rf"^{name} must be a finite non-negative number, got -1.0$"
    ):
        mt.compute_metrics(pos, np.zeros_like(pos), settings=bad)
