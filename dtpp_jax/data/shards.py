"""Data sets on disk: shards of Samples plus an index, and a seeded, prefetching batch loader.

Layout of a data set directory:
  index.json            counts per source and split, skipped inputs with reasons, shard list
  train-00000.npz ...   stacked Sample arrays (keys "scene/<field>", "truth/<field>") and
  val-00000.npz ...     "scene_id" (one string per sample); splits are by scene, never by sample

Shards are written atomically (temporary file + rename); a reader never sees half a shard.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import queue
import threading
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from dtpp_jax.config import SceneConfig
from dtpp_jax.scene import GroundTruth, Sample, Scene, field_names

INDEX_FILE = "index.json"
FORMAT_VERSION = 1


SPLITS = ("train", "val", "test")
# The closed-loop benchmark's splits (train.benchmark): SUMO seeds that training data never
# uses, and the recording-hash fractions of real data (train.make_data writes the same split,
# so real-test recordings never enter train).
SUMO_TEST_SEED = 1_000_000
SUMO_VAL_SEED = 999_999
RESERVED_SUMO_SEEDS = (SUMO_TEST_SEED, SUMO_VAL_SEED)
REAL_VAL_FRACTION = 0.1  # train.make_data's default
REAL_TEST_FRACTION = 0.5


def split_of(scene_id: str, val_fraction: float, test_fraction: float = 0.0) -> str:
    """Deterministic split by scene id (a stable hash in [0, 1], independent of the sample
    order): "val" below val_fraction, "test" above 1 - test_fraction, else "train". A test
    fraction takes scenes from train only, so the val split does not depend on it."""
    if not (val_fraction >= 0.0 and test_fraction >= 0.0 and val_fraction + test_fraction <= 1):
        raise ValueError(f"split fractions val={val_fraction}, test={test_fraction}: expected "
                         "non-negative fractions that sum to at most 1")
    bucket = int(hashlib.sha256(scene_id.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    if bucket < val_fraction:
        return "val"
    return "test" if bucket > 1.0 - test_fraction else "train"


def _flatten(sample: Sample) -> dict[str, np.ndarray]:
    out = {f"scene/{k}": np.asarray(getattr(sample.scene, k)) for k in field_names(Scene)}
    out.update({f"truth/{k}": np.asarray(getattr(sample.truth, k))
                for k in field_names(GroundTruth)})
    return out


def _unflatten(arrays: dict[str, np.ndarray]) -> Sample:
    scene = Scene(**{k: arrays[f"scene/{k}"] for k in field_names(Scene)})
    truth = GroundTruth(**{k: arrays[f"truth/{k}"] for k in field_names(GroundTruth)})
    return Sample(scene=scene, truth=truth)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


class ShardWriter:
    """Accumulates (scene_id, source, Sample) and writes fixed-size shards per split.

    Every sample is validated (shapes, dtypes, finite values) before it enters a shard.
    """

    def __init__(self, out_dir: str | os.PathLike, *, scene_cfg: SceneConfig = SceneConfig(),
                 shard_size: int = 256, val_fraction: float = 0.1, test_fraction: float = 0.0):
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.scene_cfg, self.shard_size = scene_cfg, shard_size
        self.val_fraction, self.test_fraction = val_fraction, test_fraction
        split_of("", val_fraction, test_fraction)  # checks the fractions
        self._pending: dict[str, list[tuple[str, Sample]]] = {s: [] for s in SPLITS}
        self._shards: list[dict] = []
        self.counts: dict[str, dict[str, int]] = {}
        self.skipped: list[dict[str, str]] = []
        self.scenes: dict[str, set[str]] = {s: set() for s in SPLITS}

    def add(self, scene_id: str, source: str, sample: Sample) -> None:
        sample.validate(self.scene_cfg, source=f"{source}:{scene_id}")
        split = split_of(scene_id, self.val_fraction, self.test_fraction)
        self._pending[split].append((scene_id, sample))
        self.scenes[split].add(scene_id)
        per_source = self.counts.setdefault(source, {s: 0 for s in SPLITS})
        per_source[split] += 1
        if len(self._pending[split]) >= self.shard_size:
            self._flush(split)

    def skip(self, item: str, reason: str) -> None:
        self.skipped.append({"input": item, "reason": reason})

    def _flush(self, split: str) -> None:
        items = self._pending[split]
        if not items:
            return
        number = sum(1 for s in self._shards if s["split"] == split)
        name = f"{split}-{number:05d}.npz"
        flat = [_flatten(sample) for _, sample in items]
        arrays = {k: np.stack([f[k] for f in flat]) for k in flat[0]}
        arrays["scene_id"] = np.asarray([scene_id for scene_id, _ in items])
        _atomic_savez(self.out_dir / name, arrays)
        self._shards.append({"file": name, "split": split, "count": len(items)})
        self._pending[split] = []

    def close(self, extra: dict | None = None) -> dict:
        """Flush the remainder and write index.json (atomically); returns the index."""
        for split in SPLITS:
            self._flush(split)
        index = {
            "format": FORMAT_VERSION,
            "scene_cfg": dataclasses.asdict(self.scene_cfg),
            "val_fraction": self.val_fraction,
            "test_fraction": self.test_fraction,
            "shards": self._shards,
            "counts": self.counts,
            "samples": {split: sum(s["count"] for s in self._shards if s["split"] == split)
                        for split in SPLITS},
            "scenes": {split: len(ids) for split, ids in self.scenes.items()},
            "skipped": self.skipped,
            **(extra or {}),
        }
        tmp = self.out_dir / (INDEX_FILE + ".tmp")
        tmp.write_text(json.dumps(index, indent=2))
        os.replace(tmp, self.out_dir / INDEX_FILE)
        return index


def read_index(directory: str | os.PathLike) -> dict:
    """The index of a data set directory; a clear error when it is not one."""
    path = Path(directory) / INDEX_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{directory}: not a dtpp-jax data set (no {INDEX_FILE}); "
                                f"create one with `python -m train.make_data`")
    index = json.loads(path.read_text())
    if index.get("format") != FORMAT_VERSION:
        raise ValueError(f"{path}: data set format {index.get('format')}, expected "
                         f"{FORMAT_VERSION}")
    return index


@dataclasses.dataclass
class ShardDataset:
    """All samples of one split in memory, as one batched Sample (leading axis N)."""

    samples: Sample
    scene_ids: np.ndarray
    index: dict

    def __len__(self) -> int:
        return int(self.scene_ids.shape[0])


def load_split(directory: str | os.PathLike, split: str = "train", *,
               scene_cfg: SceneConfig | None = None) -> ShardDataset:
    """Load every shard of `split`; checks the stored scene shapes against `scene_cfg`."""
    index = read_index(directory)
    if scene_cfg is not None and index["scene_cfg"] != dataclasses.asdict(scene_cfg):
        raise ValueError(f"{directory}: data set scene shapes {index['scene_cfg']} differ from "
                         f"the configuration's {dataclasses.asdict(scene_cfg)}")
    parts, ids = [], []
    for shard in index["shards"]:
        if shard["split"] != split:
            continue
        path = Path(directory) / shard["file"]
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        if arrays["scene_id"].shape[0] != shard["count"]:
            raise ValueError(f"{path}: holds {arrays['scene_id'].shape[0]} samples, the index "
                             f"says {shard['count']}")
        ids.append(arrays.pop("scene_id"))
        parts.append(arrays)
    if not parts:
        raise ValueError(f"{directory}: no samples in split {split!r} "
                         f"(index counts: {index['samples']})")
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return ShardDataset(samples=_unflatten(merged), scene_ids=np.concatenate(ids), index=index)


def load_splits(directories, split: str = "train", *,
                scene_cfg: SceneConfig | None = None) -> ShardDataset:
    """One ShardDataset of `split` from several data set directories (a list, or one string
    of comma-separated folders), concatenated in the order given. A directory without samples
    in `split` adds none; an error when none of them has any. The index holds each
    directory's index under "sources" (keyed by folder) and the summed sample counts."""
    if isinstance(directories, (str, os.PathLike)):
        directories = [d for d in str(directories).split(",") if d]
    loaded, empty = {}, []
    for directory in directories:
        try:
            loaded[str(directory)] = load_split(directory, split, scene_cfg=scene_cfg)
        except ValueError as err:
            if "no samples in split" not in str(err):
                raise
            empty.append(str(directory))
    if not loaded:
        raise ValueError(f"{', '.join(map(str, directories))}: no samples in split {split!r}")
    if len(loaded) == 1 and not empty:
        return next(iter(loaded.values()))
    parts = list(loaded.values())
    samples = _concatenate([p.samples for p in parts])
    counts = {name: int(len(part)) for name, part in loaded.items()}
    index = {"sources": {name: part.index for name, part in loaded.items()},
             "split_counts": counts, "empty": empty, "samples": {split: sum(counts.values())}}
    return ShardDataset(samples=samples, scene_ids=np.concatenate([p.scene_ids for p in parts]),
                        index=index)


def _concatenate(samples: list[Sample]) -> Sample:
    """Concatenate Samples along their leading axis with numpy (no device arrays)."""
    flat = [_flatten(s) for s in samples]
    return _unflatten({k: np.concatenate([f[k] for f in flat]) for k in flat[0]})


def take(dataset_or_samples, indices: np.ndarray) -> Sample:
    """Gather a batch of samples by index: (B,) -> Sample with leading [B]."""
    import jax

    samples = getattr(dataset_or_samples, "samples", dataset_or_samples)
    return jax.tree_util.tree_map(lambda x: x[indices], samples)


def epoch_order(num_samples: int, *, seed: int, epoch: int) -> np.ndarray:
    """The shuffled sample order of one epoch; a pure function of (seed, epoch)."""
    return np.random.default_rng([seed, epoch]).permutation(num_samples)


def batches(dataset: ShardDataset, batch_size: int, *, seed: int, epoch: int,
            start_batch: int = 0, prefetch: int = 4) -> Iterator[Sample]:
    """Shuffled fixed-shape batches of one epoch (the last partial batch is dropped).

    A background thread gathers batches ahead so the training step is not starved; the
    order depends only on (seed, epoch), so a resumed run sees exactly the same batches.
    """
    order = epoch_order(len(dataset), seed=seed, epoch=epoch)
    num_batches = len(dataset) // batch_size
    if num_batches == 0:
        raise ValueError(f"batch size {batch_size} exceeds the {len(dataset)} samples")
    slots: queue.Queue = queue.Queue(maxsize=max(prefetch, 1))
    stop = threading.Event()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                slots.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        for b in range(start_batch, num_batches):
            if not put(take(dataset, order[b * batch_size:(b + 1) * batch_size])):
                return
        put(None)

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    try:
        while (batch := slots.get()) is not None:
            yield batch
    finally:
        stop.set()


def write_dataset(items: Iterable[tuple[str, str, Sample]], out_dir: str | os.PathLike, *,
                  scene_cfg: SceneConfig = SceneConfig(), shard_size: int = 256,
                  val_fraction: float = 0.1, extra: dict | None = None) -> dict:
    """Write (scene_id, source, Sample) triples as a data set; returns the index."""
    writer = ShardWriter(out_dir, scene_cfg=scene_cfg, shard_size=shard_size,
                         val_fraction=val_fraction)
    for scene_id, source, sample in items:
        writer.add(scene_id, source, sample)
    return writer.close(extra)
