"""Build a data set of Scene shards from nuPlan feature files, ScenarioNet pickles or SUMO.

    python -m train.make_data --source nuplan --input ../shared/data/nuplan_dtpp --out data/nuplan
    python -m train.make_data --source scenarionet --input ../shared/data/scenarionet --out data/sn
    python -m train.make_data --source sumo --num-scenarios 24 --seed 0 --out data/sumo
    python -m train.make_data --source commonroad --input ../shared/data/commonroad --out data/cr
    python -m train.make_data --source argoverse2 --input ../shared/data/argoverse2 --out data/av2

Real sources (ScenarioNet, CommonRoad, Argoverse 2) put the recordings of the closed-loop
benchmark's real-test split (dtpp_jax.data.shards.REAL_TEST_FRACTION) into a "test" split, so the
train split never holds a test recording; SUMO refuses the benchmark's reserved seeds. A
ScenarioNet folder that the SUMO generator wrote (its index.json names the dataset "sumo") is
simulated traffic: it gets no test split, as with --source sumo.
Inputs that fail to load or convert are reported with the reason and skipped; the counts of
kept and skipped inputs and samples go to the index (index.json) and to stdout.

CommonRoad (dtpp_jax.data.commonroad: NGSIM, highD, exiD, SinD XML) and Argoverse 2
(dtpp_jax.data.argoverse2: log folders) are read into ScenarioNet dicts and cut like
ScenarioNet scenarios, with these differences: splits are by recording (scene id
"<dataset>:<metadata recording_id>", never by file or sample); drone recordings have no
self-driving car, so every vehicle observed from t0 to the end of the required future and
moving more than 2 m in it is an ego (--all-vehicles is implied; with Argoverse 2 it adds such
vehicles to the recorded ego); and a sample needs --min-future seconds of recorded future
(default 3 s for these sources: their time windows are 7.5-38 s long, so 8 s futures would
leave few samples; the 3 s stage-1 label needs 3 s, unobserved later steps are masked).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data.shards import REAL_TEST_FRACTION, RESERVED_SUMO_SEEDS, ShardWriter


def nuplan_items(files: list[Path], writer: ShardWriter, scene_cfg: SceneConfig,
                 planner_cfg: PlannerConfig) -> Iterator:
    from dtpp_jax.data.nuplan import load_nuplan_npz

    for file in tqdm(files, desc="nuplan", unit="file"):
        try:
            record = load_nuplan_npz(file, cfg=scene_cfg, planner_cfg=planner_cfg)
        except (ValueError, OSError) as err:
            writer.skip(str(file), str(err))
            continue
        yield record.token or file.stem, "nuplan", record.sample


def scene_identity(scenario, file: Path, source: str = "scenarionet") -> tuple[str, str]:
    """(dataset name, scene id "dataset:id") of a ScenarioNet scenario: the id that decides
    its split (dtpp_jax.data.shards.split_of): the metadata's `recording_id` where a reader
    sets one (time windows of one recording share a split), else the scenario id. `source`
    names the dataset when the scenario's metadata does not."""
    metadata = scenario.get("metadata", {})
    dataset = str(metadata.get("dataset", source))
    recording = metadata.get("recording_id") or scenario.get("id", Path(file).stem)
    return dataset, f"{dataset}:{recording}"


def scenarionet_items(files: list[Path], writer: ShardWriter, scene_cfg: SceneConfig,
                      planner_cfg: PlannerConfig, *, all_vehicles: bool,
                      stride_s: float, source: str = "scenarionet") -> Iterator:
    from dtpp_jax.data.scenarionet import load_scenario, scenario_samples

    for file in tqdm(files, desc=source, unit="file"):
        try:
            scenario = load_scenario(file)
            samples = scenario_samples(scenario, scene_cfg=scene_cfg, planner_cfg=planner_cfg,
                                       all_vehicles=all_vehicles, stride_s=stride_s,
                                       source=str(file))
        except (ValueError, KeyError, TypeError, OSError) as err:
            writer.skip(str(file), f"{type(err).__name__}: {err}")
            continue
        if not samples:
            writer.skip(str(file), "no sample fits (log too short or no valid ego window)")
        dataset, scene_id = scene_identity(scenario, file, source)
        for sample in samples:
            yield scene_id, dataset, sample


RECORDED_SOURCES = ("commonroad", "argoverse2")
RECORDED_MIN_FUTURE_S = 3.0


def recording_items(files: list[Path], writer: ShardWriter, scene_cfg: SceneConfig,
                    planner_cfg: PlannerConfig, *, source: str, all_vehicles: bool,
                    stride_s: float, min_future_s: float) -> Iterator:
    """(scene id, dataset, Sample) of CommonRoad XML files or Argoverse 2 log folders
    (module docstring); unreadable inputs and inputs without a sample are reported."""
    from dtpp_jax.data import scenarionet as sn

    reader = _reader(source)
    stride = max(int(round(stride_s / scene_cfg.dt)), 1)
    need = int(round(min_future_s / scene_cfg.dt))
    for file in tqdm(files, desc=source, unit="input"):
        try:
            scenario = reader.load_scenario(file)
            prep = sn.prepare_scenario(scenario, source=str(file))
            windows = ego_windows(prep, scene_cfg=scene_cfg, stride=stride,
                                  min_future_steps=need, all_vehicles=all_vehicles)
            samples = [sn.cut_sample(prep, w, scene_cfg=scene_cfg, planner_cfg=planner_cfg)
                       for w in windows]
        except (ValueError, KeyError, TypeError, OSError) as err:
            writer.skip(str(file), f"{type(err).__name__}: {err}")
            continue
        if not samples:
            first = prep.current_index if prep.current_index is not None else \
                scene_cfg.history_steps - 1
            why = "too short" if prep.steps <= first + need else "no vehicle observed and moving"
            writer.skip(str(file), f"no sample fits: {why} (log of {prep.steps} steps, t0 >= "
                        f"{first}, {need} future steps needed)")
        dataset, scene_id = scene_identity(scenario, file, source)
        for sample in samples:
            yield scene_id, dataset, sample


def _reader(source: str):
    if source == "commonroad":
        from dtpp_jax.data import commonroad as reader
    else:
        from dtpp_jax.data import argoverse2 as reader
    return reader


def ego_windows(prep, *, scene_cfg: SceneConfig, stride: int, min_future_steps: int,
                all_vehicles: bool) -> list:
    """Windows (ego id, t0) of a prepared scenario: t0 every `stride` steps from the first
    step with a full history (or the recorded current step) while `min_future_steps` steps
    follow; egos: the recorded SDC, plus (always without an SDC, else with all_vehicles)
    every vehicle observed at every step from t0 to t0 + min_future_steps that moves more
    than scenarionet.MIN_MOTION_M over them."""
    from dtpp_jax.data import scenarionet as sn

    tracks = prep.tracks
    first = prep.current_index if prep.current_index is not None else \
        scene_cfg.history_steps - 1
    sdc = tracks.ids.index(prep.sdc_id) if prep.sdc_id in tracks.ids else None
    windows = []
    for t0 in range(first, prep.steps - min_future_steps, stride):
        span = slice(t0, t0 + min_future_steps + 1)
        observed = np.all(tracks.valid[:, span], axis=1)
        egos = [sdc] if sdc is not None and tracks.valid[sdc, t0] else []
        if sdc is None or all_vehicles:
            travel = np.linalg.norm(tracks.xy[:, span] - tracks.xy[:, t0:t0 + 1],
                                    axis=-1).max(axis=1)
            movers = np.flatnonzero(observed & (tracks.kinds == 0) & (travel > sn.MIN_MOTION_M))
            egos += [int(k) for k in movers if k != sdc]
        windows += [sn.Window(tracks.ids[k], t0) for k in egos]
    return windows


def is_sumo_folder(folder) -> bool:
    """True for a folder that dtpp_jax.data.sumo.generate_scenarios wrote (its index.json
    names the dataset "sumo"): simulated traffic, which no real-test split holds out."""
    index = Path(folder or "") / "index.json"
    try:
        return json.loads(index.read_text()).get("dataset") == "sumo"
    except (OSError, ValueError, AttributeError):
        return False


def build(args: argparse.Namespace, extra: dict | None = None) -> dict:
    if args.source == "sumo" and args.seed in RESERVED_SUMO_SEEDS:
        raise SystemExit(f"--seed {args.seed} is reserved for the benchmark's sumo-test / "
                         "sumo-val splits (python -m train.benchmark); choose another seed")
    # Real recordings of the benchmark's real-test split go to "test", never to "train".
    real = args.source in RECORDED_SOURCES or (
        args.source == "scenarionet" and not is_sumo_folder(args.input))
    test_fraction = REAL_TEST_FRACTION if real else 0.0
    scene_cfg, planner_cfg = SceneConfig(), PlannerConfig()
    writer = ShardWriter(args.out, scene_cfg=scene_cfg, shard_size=args.shard_size,
                         val_fraction=args.val_fraction, test_fraction=test_fraction)
    started = time.perf_counter()
    if args.source == "nuplan":
        files = sorted(Path(args.input).glob("*.npz"))
        items = nuplan_items(files, writer, scene_cfg, planner_cfg)
    elif args.source in RECORDED_SOURCES:
        files = _reader(args.source).find_inputs(args.input)
        min_future = RECORDED_MIN_FUTURE_S if args.min_future is None else args.min_future
        items = recording_items(files, writer, scene_cfg, planner_cfg, source=args.source,
                                all_vehicles=args.all_vehicles, stride_s=args.stride,
                                min_future_s=min_future)
    elif args.source == "scenarionet":
        files = sorted(Path(args.input).rglob("*.pkl"))
        items = scenarionet_items(files, writer, scene_cfg, planner_cfg,
                                  all_vehicles=args.all_vehicles, stride_s=args.stride)
    else:
        from dtpp_jax.data.sumo import generate_scenarios

        out = Path(args.input or Path(args.out) / "sumo_scenarios")
        files = generate_scenarios(out, num_scenarios=args.num_scenarios, seed=args.seed)
        items = scenarionet_items(files, writer, scene_cfg, planner_cfg,
                                  all_vehicles=args.all_vehicles, stride_s=args.stride,
                                  source="sumo")
    if args.source != "sumo" and not files:
        raise SystemExit(f"{args.input}: no input files found for source {args.source}")
    num = 0
    for scene_id, source, sample in items:
        try:
            writer.add(scene_id, source, sample)
            num += 1
        except ValueError as err:  # a sample that fails validation never reaches a shard
            writer.skip(scene_id, str(err))
    seconds = time.perf_counter() - started
    index = writer.close({"source": args.source, "inputs": len(files), "seconds": seconds,
                          "samples_per_second": num / max(seconds, 1e-9), **(extra or {})})
    print(f"{args.out}: {index['samples']} samples ({index['scenes']} scenes) from "
          f"{len(files)} inputs in {seconds:.1f} s; skipped {len(index['skipped'])}")
    for item in index["skipped"]:
        print(f"  skipped {item['input']}: {item['reason']}")
    return index


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--source", choices=("nuplan", "scenarionet", "sumo")
                        + RECORDED_SOURCES, required=True)
    parser.add_argument("--input", help="input folder (nuplan/scenarionet/commonroad/"
                        "argoverse2; sumo: where to write the generated scenarios)")
    parser.add_argument("--out", required=True, help="output data set folder")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--shard-size", type=int, default=256)
    parser.add_argument("--all-vehicles", action="store_true",
                        help="ScenarioNet/SUMO/Argoverse 2: also cut samples for every moving "
                        "vehicle (CommonRoad: always)")
    parser.add_argument("--stride", type=float, default=1.0,
                        help="ScenarioNet/SUMO/CommonRoad/AV2: seconds between sample start "
                        "times")
    parser.add_argument("--min-future", type=float, default=None,
                        help="CommonRoad/AV2: seconds of recorded future a sample needs "
                        f"(default {RECORDED_MIN_FUTURE_S})")
    parser.add_argument("--num-scenarios", type=int, default=24, help="sumo: scenarios")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.source in ("nuplan", "scenarionet") + RECORDED_SOURCES and not args.input:
        parser.error(f"--input is required for --source {args.source}")
    return args


def main(argv=None) -> None:
    build(parse_args(argv))


if __name__ == "__main__":
    main()
