"""Build a data set of Scene shards from nuPlan feature files, ScenarioNet pickles or SUMO.

    python -m train.make_data --source nuplan --input ../shared/data/nuplan_dtpp --out data/nuplan
    python -m train.make_data --source scenarionet --input ../shared/data/scenarionet --out data/sn
    python -m train.make_data --source sumo --num-scenarios 24 --seed 0 --out data/sumo

Inputs that fail to load or convert are reported with the reason and skipped; the counts of
kept and skipped inputs and samples go to the index (index.json) and to stdout.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Iterator

from tqdm import tqdm

from dtpp_jax.config import PlannerConfig, SceneConfig
from dtpp_jax.data.shards import ShardWriter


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
    its split (dtpp_jax.data.shards.split_of). `source` names the dataset when the
    scenario's metadata does not."""
    dataset = str(scenario.get("metadata", {}).get("dataset", source))
    return dataset, f"{dataset}:{scenario.get('id', Path(file).stem)}"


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


def build(args: argparse.Namespace, extra: dict | None = None) -> dict:
    scene_cfg, planner_cfg = SceneConfig(), PlannerConfig()
    writer = ShardWriter(args.out, scene_cfg=scene_cfg, shard_size=args.shard_size,
                         val_fraction=args.val_fraction)
    started = time.perf_counter()
    if args.source == "nuplan":
        files = sorted(Path(args.input).glob("*.npz"))
        items = nuplan_items(files, writer, scene_cfg, planner_cfg)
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
    parser.add_argument("--source", choices=("nuplan", "scenarionet", "sumo"), required=True)
    parser.add_argument("--input", help="input folder (nuplan/scenarionet; sumo: where to "
                        "write the generated scenarios)")
    parser.add_argument("--out", required=True, help="output data set folder")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--shard-size", type=int, default=256)
    parser.add_argument("--all-vehicles", action="store_true",
                        help="ScenarioNet/SUMO: also cut samples for every moving vehicle")
    parser.add_argument("--stride", type=float, default=1.0,
                        help="ScenarioNet/SUMO: seconds between sample start times")
    parser.add_argument("--num-scenarios", type=int, default=24, help="sumo: scenarios")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.source in ("nuplan", "scenarionet") and not args.input:
        parser.error(f"--input is required for --source {args.source}")
    return args


def main(argv=None) -> None:
    build(parse_args(argv))


if __name__ == "__main__":
    main()
