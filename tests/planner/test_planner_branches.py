"""Stage-1 nodes and stage-2 candidates against the golden reference tree (README 5.5)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtpp_jax.config import PlannerConfig
from dtpp_jax.planner import (
    NO_PARENT, first_stage_branches, nearest_path_points, second_stage_candidates)

from planner_helpers import pad_paths

WRAP = PlannerConfig(wrap_negative_index=True)


def jit_stage1(cfg=PlannerConfig()):
    return jax.jit(lambda *args: first_stage_branches(*args, cfg=cfg))


def jit_stage2(cfg=PlannerConfig()):
    return jax.jit(lambda *args: second_stage_candidates(*args, cfg=cfg))
ONE_SAMPLE = 0.1 + 1e-4  # m: one path sample (chords on the arcs are a hair longer)


@pytest.fixture(scope="module")
def own_stage1(golden_sampler, golden_case_paths):
    paths, valid = golden_case_paths
    x0 = golden_sampler["case/x0"]
    fn = jax.jit(jax.vmap(lambda p, v, v0, a0: first_stage_branches(p, v, v0, a0, 15.0,
                                                                      cfg=WRAP)))
    return jax.tree_util.tree_map(np.asarray, fn(paths, valid, x0[:, 3], x0[:, 4]))


def _stage2(paths, valid, parents, parents_valid):
    fn = jax.jit(jax.vmap(lambda p, v, pa, pv: second_stage_candidates(p, v, pa, pv, 15.0,
                                                                         cfg=WRAP)))
    return jax.tree_util.tree_map(np.asarray, fn(paths, valid, parents, parents_valid))


def _golden_parents(g):
    """Golden stage-1 rows per case, padded to (24, 30, 30, 6) + (24, 30) mask."""
    parents = np.zeros((24, 30, 30, 6), np.float32)
    parents_valid = np.zeros((24, 30), bool)
    for case in range(24):
        rows = np.flatnonzero(g["stage1/case"] == case)
        parents[case, : len(rows)] = g["stage1/trajs"][rows, :, :6]
        parents_valid[case, : len(rows)] = True
    return parents, parents_valid


def test_stage1_counts_and_rows_match_golden(golden_sampler, golden_case_paths, own_stage1):
    g = golden_sampler
    b = own_stage1
    assert b.traj.shape == (24, 30, 30, 6) and b.valid.shape == (24, 30)
    np.testing.assert_array_equal(b.valid.sum(axis=1), g["stage1/n"])
    # Kept rows in (case, path, speed) order are exactly the golden rows.
    ours, ref = b.traj[b.valid], g["stage1/trajs"][:, :, :6]
    np.testing.assert_allclose(ours[..., 3:5], ref[..., 3:5], atol=2e-5, rtol=0)
    position_error = np.linalg.norm(ours[..., :2] - ref[..., :2], axis=-1)
    assert position_error.max() <= ONE_SAMPLE
    assert np.mean(position_error > 1e-6) < 0.05  # index flips are rare
    # Every kept row is read exactly from its path at its end index.
    paths, _ = golden_case_paths
    case, slot = np.nonzero(b.valid)
    end_rows = paths[case, b.path_index[case, slot], b.end_index[case, slot]]
    np.testing.assert_array_equal(ours[:, -1][:, [0, 1, 2, 5]], end_rows)
    assert np.all(b.traj[~b.valid] == 0) and np.all(b.parent == NO_PARENT)
    np.testing.assert_array_equal(b.target_speed[:, :10], g["stage1/v_grid"])


def test_stage2_from_golden_parents_matches_golden(golden_sampler, golden_case_paths):
    """Same parents as the reference -> same offsets: counts exact, rows within one sample."""
    g = golden_sampler
    parents, parents_valid = _golden_parents(g)
    pool = _stage2(*golden_case_paths, parents, parents_valid)
    assert pool.traj.shape == (24, 30, 15, 80, 6)
    counts = pool.valid.sum(axis=-1)[parents_valid]
    np.testing.assert_array_equal(np.where(counts == 0, -1, counts), g["stage2/n"])
    children = pool.traj[pool.valid]
    ref = g["stage2/trajs"][..., :6]
    np.testing.assert_allclose(children[:, 30:, 3:5], ref[..., 3:5], atol=2e-5, rtol=0)
    error = np.linalg.norm(children[:, 30:, :2] - ref[..., :2], axis=-1)
    assert error.max() <= ONE_SAMPLE
    # The first 30 steps are the parent, unchanged.
    case, parent, _ = np.nonzero(pool.valid)
    np.testing.assert_array_equal(children[:, :30], parents[case, parent])
    np.testing.assert_array_equal(pool.parent[pool.valid], parent)


def test_stage2_from_own_parents_matches_golden(golden_sampler, golden_case_paths, own_stage1):
    """Our own stage 1 feeds stage 2: counts exact, rows within 0.2 m (README 5.5 test 5)."""
    g = golden_sampler
    pool = _stage2(*golden_case_paths, own_stage1.traj, own_stage1.valid)
    counts = pool.valid.sum(axis=-1)[own_stage1.valid]
    np.testing.assert_array_equal(np.where(counts == 0, -1, counts), g["stage2/n"])
    children = pool.traj[pool.valid][:, 30:]
    ref = g["stage2/trajs"][..., :6]
    np.testing.assert_allclose(children[..., 3:5], ref[..., 3:5], atol=2e-5, rtol=0)
    assert np.linalg.norm(children[..., :2] - ref[..., :2], axis=-1).max() <= 0.2


def test_path_passing_and_offsets(golden_paths32):
    paths, valid = pad_paths(golden_paths32)
    # A point on A (and B) at 5 m; the lane change C is already 0.12 m to the left there.
    index, distance = nearest_path_points(paths, valid, jnp.asarray([5.0, 0.0]))
    np.testing.assert_array_equal(np.asarray(index)[:2], [50, 50])
    assert float(distance[0]) < 1e-6 and float(distance[2]) > 0.1
    # A parent ending 1 m off every path has no children; a valid one on A has some.
    parent = np.zeros((2, 30, 6), np.float32)
    parent[:, -1, :2] = [[5.0, 1.0], [5.0, 0.0]]
    parent[:, -1, 3] = 1.0  # children end before 40 m, where A and B are the same path
    pool = jit_stage2()(paths, valid, parent, np.array([True, True]), 15.0)
    counts = np.asarray(pool.valid).sum(axis=-1)
    assert counts[0] == 0 and counts[1] > 0
    # B's children duplicate A's (de-duplicated); C does not pass the point.
    np.testing.assert_array_equal(np.asarray(pool.valid)[1], [True] * 5 + [False] * 10)
    np.testing.assert_allclose(np.asarray(pool.traj)[1, :5, 30, 0], 5.0, atol=0.2)


def test_invalid_paths_and_parents_give_no_branches(golden_paths32):
    paths, valid = pad_paths(golden_paths32[:1])  # paths 1 and 2 are padding
    nodes = jit_stage1()(paths, valid, 9.23, 0.0, 15.0)
    assert not np.asarray(nodes.valid)[10:].any() and np.asarray(nodes.valid)[:10].any()
    pool = jit_stage2()(paths, valid, np.asarray(nodes.traj)[:3], np.array([True, False, True]),
                        15.0)
    assert not np.asarray(pool.valid)[1].any() and np.asarray(pool.valid)[0].any()
    assert not np.asarray(pool.valid)[:, 5:].any()


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="paths has shape"):
        first_stage_branches(jnp.zeros((3, 10, 3)), jnp.ones((3, 10), bool), 1.0, 0.0, 15.0,
                             cfg=PlannerConfig())
    with pytest.raises(ValueError, match="paths_valid"):
        first_stage_branches(jnp.zeros((3, 10, 4)), jnp.ones((3, 10)), 1.0, 0.0, 15.0,
                             cfg=PlannerConfig())
    with pytest.raises(ValueError, match="parents"):
        second_stage_candidates(jnp.zeros((3, 10, 4)), jnp.ones((3, 10), bool),
                                jnp.zeros((5, 30, 7)), jnp.ones(5, bool), 15.0,
                                cfg=PlannerConfig())


def test_dynamic_limits_remove_infeasible_nodes(golden_case_paths):
    paths, valid = golden_case_paths
    limited = dataclasses.replace(WRAP, dynamic_limits=True, accel_range=(-1.0, 1.0))
    # Case 11: path set 0, v0 = 14, a0 = 1.5 > 1: every node starts infeasible.
    nodes = jit_stage1(limited)(paths[11], valid[11], 14.0, 1.5, 15.0)
    assert not np.asarray(nodes.valid).any()
    nodes = jit_stage1(limited)(paths[10], valid[10], 14.0, 0.0, 15.0)
    plain = jit_stage1(WRAP)(paths[10], valid[10], 14.0, 0.0, 15.0)
    assert 0 < np.asarray(nodes.valid).sum() < np.asarray(plain.valid).sum()
