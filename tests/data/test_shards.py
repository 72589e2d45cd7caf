"""Shards on disk: round trip, split by scene, seeded loader, refusal of bad inputs."""
import json

import numpy as np
import pytest

from dtpp_jax.data import shards
from dtpp_jax.data.synthetic import synthetic_batch
from dtpp_jax.scene import field_names, Scene, GroundTruth


@pytest.fixture(scope="module")
def samples():
    return synthetic_batch(7, 12, build_paths=False)


def _write(tmp_path, samples, **kwargs):
    items = [(f"scene-{i // 2}", "synthetic", s) for i, s in enumerate(samples)]
    return shards.write_dataset(items, tmp_path, shard_size=4, val_fraction=0.3, **kwargs)


def test_round_trip_is_exact_and_splits_by_scene(tmp_path, samples):
    index = _write(tmp_path, samples)
    assert index["samples"]["train"] + index["samples"]["val"] == len(samples)
    assert index["samples"]["val"] > 0 and index["samples"]["train"] > 0
    by_id = {}
    for split in ("train", "val"):
        data = shards.load_split(tmp_path, split)
        for row, scene_id in enumerate(data.scene_ids):
            assert shards.split_of(str(scene_id), 0.3) == split
            by_id.setdefault(str(scene_id), []).append(shards.take(data, np.asarray([row])))
    # Both samples of a scene land in the same split; arrays come back bit-identical.
    for i, sample in enumerate(samples):
        stored = by_id[f"scene-{i // 2}"][i % 2]
        for name in field_names(Scene):
            np.testing.assert_array_equal(getattr(stored.scene, name)[0], getattr(sample.scene, name))
        for name in field_names(GroundTruth):
            np.testing.assert_array_equal(getattr(stored.truth, name)[0], getattr(sample.truth, name))


def test_loader_order_depends_only_on_seed_and_epoch(tmp_path, samples):
    _write(tmp_path, samples)
    data = shards.load_split(tmp_path, "train")
    first = [b.scene.ego_past for b in shards.batches(data, 2, seed=3, epoch=1)]
    again = [b.scene.ego_past for b in shards.batches(data, 2, seed=3, epoch=1)]
    other = [b.scene.ego_past for b in shards.batches(data, 2, seed=3, epoch=2)]
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    assert not all(np.array_equal(a, b) for a, b in zip(first, other))
    resumed = [b.scene.ego_past for b in shards.batches(data, 2, seed=3, epoch=1, start_batch=1)]
    assert all(np.array_equal(a, b) for a, b in zip(first[1:], resumed))
    assert all(b.shape[0] == 2 for b in first)  # fixed shapes: the partial batch is dropped


def test_invalid_samples_never_reach_a_shard(tmp_path, samples):
    bad = samples[0].replace(scene=samples[0].scene.replace(
        ego_past=np.full_like(samples[0].scene.ego_past, np.nan)))
    writer = shards.ShardWriter(tmp_path)
    with pytest.raises(ValueError, match="ego_past.*NaN"):
        writer.add("scene-x", "synthetic", bad)
    writer.add("scene-y", "synthetic", samples[1])
    index = writer.close()
    assert index["samples"]["train"] + index["samples"]["val"] == 1


def test_clear_errors_for_wrong_directories_and_shapes(tmp_path, samples):
    with pytest.raises(FileNotFoundError, match="not a dtpp-jax data set"):
        shards.load_split(tmp_path / "missing")
    _write(tmp_path, samples)
    from dtpp_jax.config import SceneConfig

    with pytest.raises(ValueError, match="scene shapes"):
        shards.load_split(tmp_path, "train", scene_cfg=SceneConfig(num_agents=10))
    index = json.loads((tmp_path / "index.json").read_text())
    index["shards"][0]["count"] += 1
    (tmp_path / "index.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match="the index says"):
        shards.load_split(tmp_path, index["shards"][0]["split"])


def test_several_folders_load_as_their_union_in_order(tmp_path, samples):
    first, second = tmp_path / "a", tmp_path / "b"
    _write(first, samples[:4])
    _write(second, samples[4:])
    a, b = shards.load_split(first, "train"), shards.load_split(second, "train")
    union = shards.load_splits(f"{first},{second}", "train")
    assert len(union) == len(a) + len(b)
    assert list(union.scene_ids) == list(a.scene_ids) + list(b.scene_ids)
    np.testing.assert_array_equal(union.samples.scene.ego_past,
                                  np.concatenate([a.samples.scene.ego_past,
                                                  b.samples.scene.ego_past]))
    assert union.index["split_counts"] == {str(first): len(a), str(second): len(b)}
    # A folder with no samples of the split adds none; with none at all it is an error.
    only_train = tmp_path / "c"
    items = [("scene-x", "synthetic", samples[0])]
    shards.write_dataset(items, only_train, shard_size=4, val_fraction=0.0)
    assert len(shards.load_splits([only_train, first], "val")) == len(
        shards.load_split(first, "val"))
    with pytest.raises(ValueError, match="no samples in split 'val'"):
        shards.load_splits([only_train], "val")
