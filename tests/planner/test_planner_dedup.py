"""Endpoint de-duplication: a plain Python loop and the golden raw/kept decisions."""
import jax
import numpy as np
import pytest

from dtpp_jax.planner import dedup_endpoints


def python_dedup(points, valid, radius):
    kept = []
    for i, (point, ok) in enumerate(zip(points, valid)):
        if ok and all(np.linalg.norm(point - points[j]) >= radius for j in kept):
            kept.append(i)
    return np.isin(np.arange(len(points)), kept)


def test_dedup_matches_python_loop_on_random_points():
    rng = np.random.default_rng(0)
    batch, count = 40, 45
    # Clustered points so that chains (a drop next to a kept one) occur often.
    centres = rng.uniform(-3, 3, (batch, 6, 2))
    points = (centres[np.arange(batch)[:, None], rng.integers(0, 6, (batch, count))]
              + rng.normal(0, 0.4, (batch, count, 2))).astype(np.float32)
    valid = rng.uniform(size=(batch, count)) < 0.8
    kept = np.asarray(jax.jit(jax.vmap(lambda p, v: dedup_endpoints(p, v, 0.5)))(points, valid))
    expected = np.stack([python_dedup(p, v, np.float32(0.5)) for p, v in zip(points, valid)])
    np.testing.assert_array_equal(kept, expected)
    assert 0 < kept.sum() < valid.sum()  # both outcomes happen


def test_dedup_invalid_never_blocks_and_radius_is_strict():
    points = np.array([[0.0, 0.0], [0.3, 0.0], [0.5, 0.0], [0.75, 0.0]], np.float32)
    kept = dedup_endpoints(points, np.array([False, True, True, True]), 0.5)
    # 0 is invalid so it blocks nothing: 1 is kept; 2 (0.2 m) and 3 (0.45 m) are dropped.
    np.testing.assert_array_equal(np.asarray(kept), [False, True, False, False])
    kept = dedup_endpoints(points[[0, 2]], np.array([True, True]), 0.5)
    np.testing.assert_array_equal(np.asarray(kept), [True, True])  # distance 0.5 is kept


def test_dedup_bad_shapes_raise():
    with pytest.raises(ValueError, match="expected \\(M, 2\\)"):
        dedup_endpoints(np.zeros((4, 3), np.float32), np.ones(4, bool), 0.5)


def test_dedup_reproduces_golden_kept(golden_sampler):
    """README 5.5 test 4: raw/kept, de-duplicated per gen_trajectories call (stage 1: per
    case, all paths shared; stage 2: per parent leaf), from the reference endpoints."""
    g = golden_sampler
    group = np.where(g["raw/stage"] == 1, g["raw/case"], 1000 + g["raw/parent"])
    order = np.argsort(group, kind="stable")  # keeps call order inside each group
    groups, starts, sizes = np.unique(group[order], return_index=True, return_counts=True)
    width = sizes.max()
    endpoints = np.zeros((len(groups), width, 2), np.float32)
    returned = np.zeros((len(groups), width), bool)
    slot = np.full(group.shape, -1)
    for row, (start, size) in enumerate(zip(starts, sizes)):
        calls = order[start:start + size]
        last = g["raw/N"][calls]
        ends = g["raw/traj"][calls, last, :2]
        endpoints[row, :size] = np.nan_to_num(ends)
        returned[row, :size] = g["raw/returned"][calls]
        slot[calls] = row * width + np.arange(size)
    kept = np.asarray(jax.jit(jax.vmap(lambda p, v: dedup_endpoints(p, v, 0.5)))(
        endpoints, returned)).reshape(-1)
    np.testing.assert_array_equal(kept[slot], g["raw/kept"])
    assert g["raw/kept"].sum() == 1971
