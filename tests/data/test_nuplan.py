"""nuPlan feature files: reading the shared samples, the save/load round trip, bad input."""
import dataclasses
import re

import numpy as np
import pytest

from shared_data import NUPLAN_DIR, require
from dtpp_jax.config import SceneConfig
from dtpp_jax.data.nuplan import (NUPLAN_KEYS, DataFormatError, load_nuplan_dir,
                                  load_nuplan_npz, save_nuplan_npz)
from dtpp_jax.scene import Sample, Scene

BOSTON = "us-ma-boston_e965b4e6be5f50ac.npz"


@pytest.fixture(scope="module")
def boston_arrays():
    with np.load(require(NUPLAN_DIR / BOSTON), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def _write(path, arrays):
    np.savez(path, **arrays)
    return path


def _expect_error(path, *fragments):
    with pytest.raises(DataFormatError) as info:
        load_nuplan_npz(path, build_paths=False)
    message = str(info.value)
    for fragment in (str(path),) + fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


def test_shared_files_shapes_and_masks(nuplan_files):
    cfg = SceneConfig()
    assert len(nuplan_files) == 3
    for file in nuplan_files:
        record = load_nuplan_npz(file, build_paths=False)
        scene, truth = record.sample.scene, record.sample.truth
        assert scene.lanes.shape == (40, 50, 7) and scene.lanes.dtype == np.float32
        assert scene.agents_past.shape == (20, 21, 11)
        assert truth.agents_future.shape == (20, 80, 3)
        for mask in (scene.agents_valid, scene.agents_past_valid, scene.lanes_valid,
                     scene.crosswalks_valid, scene.route_lanes_valid, truth.agents_future_valid):
            assert mask.dtype == np.bool_
        # Masks agree with the zeros of the format: a masked lane point is (0, 0).
        assert np.all(scene.lanes[~scene.lanes_valid][:, :2] == 0)
        assert np.all(np.any(scene.lanes[scene.lanes_valid][:, :2] != 0, axis=-1))
        # An agent's past can only be valid where the agent itself is.
        assert not np.any(scene.agents_past_valid & ~scene.agents_valid[:, None])
        assert record.first_stage_trees.shape[1:] == (30, 7)
        assert record.second_stage_trees.shape[1:] == (80, 7)
        assert record.map_name and record.token
        scene.validate(cfg)


def test_boston_counts(nuplan_files):
    record = load_nuplan_npz(require(NUPLAN_DIR / BOSTON), build_paths=False)
    scene = record.sample.scene
    assert record.map_name == "us-ma-boston"
    assert int(scene.agents_valid.sum()) == 20
    assert int(scene.lanes_valid.any(axis=1).sum()) == 33
    assert int(scene.route_lanes_valid.any(axis=1).sum()) == 6
    assert record.first_stage_trees.shape == (10, 30, 7)


def test_round_trip_is_bit_identical(nuplan_files, tmp_path):
    for file in nuplan_files:
        first = load_nuplan_npz(file, build_paths=False)
        out = tmp_path / file.name
        save_nuplan_npz(out, first.sample, map_name=first.map_name, token=first.token,
                        first_stage_trees=first.first_stage_trees,
                        second_stage_trees=first.second_stage_trees)
        second = load_nuplan_npz(out, build_paths=False)
        assert (second.map_name, second.token) == (first.map_name, first.token)
        for part in ("scene", "truth"):
            a, b = getattr(first.sample, part), getattr(second.sample, part)
            for field in dataclasses.fields(a):
                x, y = np.asarray(getattr(a, field.name)), np.asarray(getattr(b, field.name))
                assert x.dtype == y.dtype and x.shape == y.shape, field.name
                assert np.array_equal(x, y), f"{file.name}: {part}.{field.name} changed"
        np.testing.assert_array_equal(second.first_stage_trees, first.first_stage_trees)
        np.testing.assert_array_equal(second.second_stage_trees, first.second_stage_trees)
        assert not list(tmp_path.glob("*.tmp.npz"))  # the atomic write left nothing behind


def test_missing_key(boston_arrays, tmp_path):
    arrays = dict(boston_arrays)
    del arrays["map_lanes"]
    _expect_error(_write(tmp_path / "missing.npz", arrays), "'map_lanes'", "(40, 50, 7)",
                  "missing")


def test_wrong_shape(boston_arrays, tmp_path):
    arrays = dict(boston_arrays, neighbor_agents_past=boston_arrays["neighbor_agents_past"][:19])
    _expect_error(_write(tmp_path / "shape.npz", arrays), "'neighbor_agents_past'",
                  "(20, 21, 11)", "(19, 21, 11)")


def test_wrong_tree_shape(boston_arrays, tmp_path):
    trees = boston_arrays["first_stage_ego_trajectory"][:, :29]
    arrays = dict(boston_arrays, first_stage_ego_trajectory=trees)
    _expect_error(_write(tmp_path / "tree.npz", arrays), "'first_stage_ego_trajectory'",
                  "(N, 30, 7)")


def test_wrong_dtype(boston_arrays, tmp_path):
    arrays = dict(boston_arrays, ego_agent_past=boston_arrays["ego_agent_past"].astype(np.int64))
    _expect_error(_write(tmp_path / "dtype.npz", arrays), "'ego_agent_past'", "(21, 7)",
                  "int64")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite(boston_arrays, tmp_path, bad):
    future = boston_arrays["ego_agent_future"].copy()
    future[40, 1] = bad
    arrays = dict(boston_arrays, ego_agent_future=future)
    _expect_error(_write(tmp_path / "nonfinite.npz", arrays), "'ego_agent_future'", "(80, 3)",
                  "NaN or Inf")


def test_pickled_object_array(boston_arrays, tmp_path):
    objects = np.empty((40, 50, 7), dtype=object)
    objects[...] = 0.0
    arrays = dict(boston_arrays, map_lanes=objects)
    _expect_error(_write(tmp_path / "pickled.npz", arrays), "'map_lanes'", "(40, 50, 7)",
                  "pickled")


def test_truncated_file(tmp_path):
    good = require(NUPLAN_DIR / BOSTON).read_bytes()
    path = tmp_path / "truncated.npz"
    path.write_bytes(good[: len(good) // 2])
    _expect_error(path, "not a readable .npz")


def test_damaged_member(tmp_path):
    """A byte flipped inside one array's data: the zip CRC check names the key."""
    good = bytearray(require(NUPLAN_DIR / BOSTON).read_bytes())
    start = good.index(b"map_lanes.npy")
    offset = start + 2000  # inside the map_lanes member's data, past its .npy header
    good[offset] ^= 0xFF
    path = tmp_path / "damaged.npz"
    path.write_bytes(bytes(good))
    _expect_error(path, "'map_lanes'", "(40, 50, 7)", "damaged")


def test_not_an_archive(tmp_path):
    path = tmp_path / "single.npz"
    with open(path, "wb") as handle:
        np.save(handle, np.zeros(3, np.float32))
    _expect_error(path, "not an .npz archive")


def test_directory_counts_and_reports_bad_file(nuplan_files, tmp_path, capsys):
    for file in nuplan_files:
        (tmp_path / file.name).write_bytes(file.read_bytes())
    (tmp_path / "zz_corrupt.npz").write_bytes(b"this is not a zip archive")
    records, report = load_nuplan_dir(tmp_path, build_paths=False)
    assert report.kept == len(records) == len(nuplan_files)
    assert [name for name, _ in report.skipped] == [str(tmp_path / "zz_corrupt.npz")]
    assert "not a readable .npz" in report.skipped[0][1]
    printed = capsys.readouterr().out
    assert "skipped 1" in printed and "zz_corrupt.npz" in printed
    with pytest.raises(FileNotFoundError, match="not a directory"):
        load_nuplan_dir(tmp_path / "absent")


def test_keys_table_matches_reference():
    assert NUPLAN_KEYS["map_lanes"] == (40, 50, 7)
    assert NUPLAN_KEYS["neighbor_agents_past"] == (20, 21, 11)


# ----------------------------------------------------------------------------- Scene.validate


@pytest.fixture(scope="module")
def boston_sample() -> Sample:
    return load_nuplan_npz(require(NUPLAN_DIR / BOSTON)).sample


def test_validate_accepts_scene_and_batch(boston_sample):
    scene = boston_sample.scene
    assert scene.validate() is scene
    batch = Scene(**{f.name: np.stack([getattr(scene, f.name)] * 2)
                     for f in dataclasses.fields(scene)})
    batch.validate()


@pytest.mark.parametrize("field, value, pattern", [
    ("lanes", np.zeros((40, 49, 7), np.float32), r"'lanes' has shape \(40, 49, 7\), expected "
                                                   r"\(40, 50, 7\)"),
    ("agents_valid", np.ones((20,), np.int32), r"'agents_valid' has dtype int32, expected bool"),
    ("ego_past", np.full((21, 7), np.nan, np.float32), r"'ego_past' contains NaN or Inf"),
    ("speed_limit", np.float32(np.inf), r"'speed_limit' contains NaN or Inf"),
    ("paths_valid", np.zeros((3, 1499), bool), r"'paths_valid' has shape \(3, 1499\), expected "
                                                r"\(3, 1500\)"),
    ("crosswalks", np.zeros((2, 2, 5, 30, 3), np.float32), r"optionally with one leading batch"),
])
def test_validate_errors(boston_sample, field, value, pattern):
    scene = boston_sample.scene.replace(**{field: value})
    with pytest.raises(ValueError, match=pattern) as info:
        scene.validate(source="my_scene.npz")
    assert str(info.value).startswith("my_scene.npz")


def test_validate_batch_mismatch(boston_sample):
    scene = boston_sample.scene
    batch = Scene(**{f.name: np.stack([getattr(scene, f.name)] * 2)
                     for f in dataclasses.fields(scene)})
    batch = batch.replace(lanes=np.stack([scene.lanes] * 3))
    with pytest.raises(ValueError, match=re.escape("'lanes' has batch shape (3,)")):
        batch.validate()
