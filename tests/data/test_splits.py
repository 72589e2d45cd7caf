"""Scene splits: deterministic by scene id, a test fraction takes scenes from train only
(val is unchanged), fractions are checked, and the benchmark's real split is the one
make_data writes."""
import numpy as np
import pytest

from dtpp_jax.data.shards import ShardWriter, split_of

IDS = [f"waymo:scene-{i}" for i in range(4000)]


def test_test_fraction_takes_from_train_only():
    before = [split_of(i, 0.1) for i in IDS]
    after = [split_of(i, 0.1, 0.5) for i in IDS]
    assert all((a == "val") == (b == "val") for a, b in zip(after, before))
    assert all(b == "train" for a, b in zip(after, before) if a == "test")
    shares = {s: np.mean([a == s for a in after]) for s in ("train", "val", "test")}
    assert abs(shares["test"] - 0.5) < 0.03 and abs(shares["val"] - 0.1) < 0.02
    assert split_of("waymo:scene-7", 0.1, 0.5) == split_of("waymo:scene-7", 0.1, 0.5)


@pytest.mark.parametrize("val, test", [(-0.1, 0.0), (0.6, 0.5), (0.1, -0.2)])
def test_bad_fractions_are_rejected(val, test, tmp_path):
    with pytest.raises(ValueError, match="split fractions"):
        split_of("x", val, test)
    with pytest.raises(ValueError, match="split fractions"):
        ShardWriter(tmp_path, val_fraction=val, test_fraction=test)


def test_benchmark_real_split_matches_the_shard_split():
    from dtpp_jax.data.shards import REAL_TEST_FRACTION, REAL_VAL_FRACTION
    from train.benchmark import real_split

    assert all(real_split(i) == split_of(i, REAL_VAL_FRACTION, REAL_TEST_FRACTION)
               for i in IDS[:500])


def test_only_generated_sumo_folders_skip_the_real_test_split(tmp_path):
    import json

    from train.make_data import is_sumo_folder

    assert not is_sumo_folder(tmp_path) and not is_sumo_folder(None)
    (tmp_path / "index.json").write_text(json.dumps({"dataset": "waymo"}))
    assert not is_sumo_folder(tmp_path)
    (tmp_path / "index.json").write_text(json.dumps({"dataset": "sumo", "scenarios": []}))
    assert is_sumo_folder(tmp_path)
    (tmp_path / "index.json").write_text("{truncated")
    assert not is_sumo_folder(tmp_path)
