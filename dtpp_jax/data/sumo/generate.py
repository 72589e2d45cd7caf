"""Generating data sets of SUMO scenarios (one ScenarioNet pickle each, plus index.json).

A scenario is fully determined by (seed, index): the network kind is kinds[index % len(kinds)],
and one numpy SeedSequence([seed, index, attempt]) draws the network knobs, the demand and
SUMO's own --seed. An attempt is re-drawn (attempt + 1) when its recording has a collision or
a teleport, two vehicle boxes overlap, or no car spans the whole recording. No wall-clock time
or temporary path enters a file, so the same seed gives the same bytes.
"""
from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import pickle
import tempfile
from pathlib import Path

import numpy as np

from dtpp_jax.data.sumo import binaries
from dtpp_jax.data.sumo.demand import build_demand
from dtpp_jax.data.sumo.map_features import export_map
from dtpp_jax.data.sumo.networks import KINDS, build_network
from dtpp_jax.data.sumo.quality import driving_quality
from dtpp_jax.data.sumo.recorder import STEP_S, record
from dtpp_jax.data.sumo.scenario import NoEgoError, build_scenario

INDEX_FILE = "index.json"
MAX_ATTEMPTS = 6  # re-draws of a recording with a collision / teleport or without an ego
DEFAULT_DATASET = {"num_scenarios": 24, "seed": 0, "duration_s": 20.0, "warmup_s": 60.0}


def generate_scenarios(out_dir: str | os.PathLike, *, num_scenarios: int, seed: int,
                       kinds: tuple[str, ...] = KINDS, duration_s: float = 20.0,
                       warmup_s: float = 60.0, current_time_index: int = 20, workers: int = 1,
                       progress: bool = True) -> list[Path]:
    """Simulate `num_scenarios` SUMO scenarios and write them to `out_dir`.

    Each scenario records T = round(duration_s / 0.1) + 1 steps at 10 Hz after `warmup_s` s of
    simulated warm-up. Writes `sd_sumo_<kind>_<seed>_<index>.pkl` (pickle protocol 4) and
    `index.json`. Returns the pickle paths in index order. Deterministic in `seed`.

    Raises ValueError for bad arguments (unknown kind, non-positive counts or durations),
    SumoUnavailableError when the SUMO extra is not installed, NoEgoError when no attempt of
    a scenario gives a clean recording (module docstring).
    """
    jobs = _jobs(num_scenarios=num_scenarios, seed=seed, kinds=kinds, duration_s=duration_s,
                 warmup_s=warmup_s, current_time_index=current_time_index, workers=workers)
    binaries.binary("sumo")  # fail early and clearly without the extra
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    entries = _run_jobs(jobs, out, workers=workers, progress=progress)
    index = {"format": "scenarionet", "dataset": "sumo",
             "generator": generator_params(num_scenarios=num_scenarios, seed=seed, kinds=kinds,
                                           duration_s=duration_s, warmup_s=warmup_s,
                                           current_time_index=current_time_index),
             "scenarios": entries}
    _write_atomic(out / INDEX_FILE, (json.dumps(index, indent=1, sort_keys=True) + "\n").encode())
    return [out / entry["file"] for entry in entries]


def generator_params(*, num_scenarios: int, seed: int, kinds: tuple[str, ...],
                     duration_s: float, warmup_s: float, current_time_index: int) -> dict:
    """The arguments that determine a data set (stored in index.json; JSON types only)."""
    return {"num_scenarios": int(num_scenarios), "seed": int(seed), "kinds": list(kinds),
            "duration_s": float(duration_s), "warmup_s": float(warmup_s),
            "current_time_index": int(current_time_index), "sumo_version": binaries.version()}


def ensure_default_dataset(cache_dir: str | os.PathLike, *, workers: int = 1,
                           progress: bool = True, **overrides) -> Path:
    """The project's built-in SUMO data set (24 scenarios x 20 s of mixed kinds) under
    `cache_dir`, generated on first use and reused when its index and files are complete.

    `overrides` may change num_scenarios, seed, duration_s, warmup_s (tests use small sets).
    Returns the data set folder (holding index.json and the pickles).
    """
    unknown = set(overrides) - set(DEFAULT_DATASET)
    if unknown:
        raise ValueError(f"ensure_default_dataset: unknown option(s) {sorted(unknown)}; "
                         f"allowed: {sorted(DEFAULT_DATASET)}")
    spec = {**DEFAULT_DATASET, **overrides}
    folder = Path(cache_dir) / (f"sumo_s{spec['seed']}_n{spec['num_scenarios']}"
                                f"_d{spec['duration_s']:g}_w{spec['warmup_s']:g}")
    expected = generator_params(kinds=KINDS, current_time_index=20, **spec)
    if not dataset_complete(folder, expected):
        generate_scenarios(folder, kinds=KINDS, workers=workers, progress=progress, **spec)
    return folder


def dataset_complete(folder: Path, expected_params: dict) -> bool:
    """True when `folder`/index.json has `expected_params` and every listed file has its size."""
    try:
        index = json.loads((folder / INDEX_FILE).read_text())
    except (OSError, ValueError):
        return False
    if index.get("generator") != expected_params:
        return False
    entries = index.get("scenarios", [])
    return len(entries) == expected_params["num_scenarios"] and all(
        (folder / e["file"]).is_file() and (folder / e["file"]).stat().st_size == e["bytes"]
        for e in entries)


def _jobs(*, num_scenarios: int, seed: int, kinds: tuple[str, ...], duration_s: float,
          warmup_s: float, current_time_index: int, workers: int) -> list[dict]:
    """Validated per-scenario job descriptions (plain dicts, picklable for worker processes)."""
    if isinstance(kinds, str):
        raise ValueError(f"kinds must be a tuple of kinds, got the string {kinds!r}")
    bad = [k for k in kinds if k not in KINDS]
    if bad or not kinds:
        raise ValueError(f"unknown SUMO scenario kind(s) {bad or list(kinds)}; expected a "
                         f"non-empty tuple of {KINDS}")
    if int(num_scenarios) < 1 or int(workers) < 1:
        raise ValueError(f"num_scenarios ({num_scenarios}) and workers ({workers}) must be >= 1")
    if not (duration_s > 0.0 and warmup_s >= 0.0 and np.isfinite(duration_s + warmup_s)):
        raise ValueError(f"duration_s ({duration_s}) must be > 0 and warmup_s ({warmup_s}) >= 0")
    num_steps = int(round(duration_s / STEP_S)) + 1
    if not 0 <= current_time_index < num_steps:
        raise ValueError(f"current_time_index {current_time_index} outside [0, {num_steps})")
    return [{"seed": int(seed), "index": index, "kind": kinds[index % len(kinds)],
             "num_steps": num_steps, "warmup_s": float(warmup_s),
             "current_time_index": int(current_time_index)} for index in range(num_scenarios)]


def _run_jobs(jobs: list[dict], out: Path, *, workers: int, progress: bool) -> list[dict]:
    from tqdm.auto import tqdm

    bar = tqdm(total=len(jobs), desc="SUMO scenarios", unit="scene", disable=not progress)
    try:
        if workers == 1:
            entries = []
            for job in jobs:
                entries.append(_generate_one(job, str(out)))
                bar.update()
            return entries
        # spawn: libsumo holds one simulation per process; never fork a process using JAX.
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
            futures = [pool.submit(_generate_one, job, str(out)) for job in jobs]
            for _ in concurrent.futures.as_completed(futures):
                bar.update()
            return [f.result() for f in futures]
    finally:
        bar.close()


def simulate_scenario(job: dict, work_dir: Path) -> dict:
    """Build the network, demand and SUMO run of one job; return its scenario dict (the first
    attempt with a clean recording: no collision, no teleport, an ego)."""
    import sumolib

    reasons = []
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([job["seed"], job["index"], attempt]))
        attempt_dir = work_dir / f"attempt{attempt}"
        network = build_network(job["kind"], rng, attempt_dir)
        net = sumolib.net.readNet(str(network.net_file), withInternal=True)
        duration_s = (job["num_steps"] - 1) * STEP_S
        demand = build_demand(net, job["kind"], rng, attempt_dir / "demand.rou.xml",
                              end_time_s=job["warmup_s"] + duration_s,
                              with_pedestrians=network.has_sidewalks)
        sumo_seed = int(rng.integers(1, 2**31 - 1))
        recording = record(network.net_file, demand.route_file, seed=sumo_seed,
                           warmup_s=job["warmup_s"], num_steps=job["num_steps"])
        if recording.collisions or recording.teleports:
            reasons.append(f"attempt {attempt}: {len(recording.collisions)} collision(s), "
                           f"{recording.teleports} teleport(s)")
            continue
        map_export = export_map(net)
        scenario_id = f"sumo_{job['kind']}_{job['seed']}_{job['index']:04d}"
        metadata = {"sumo_kind": job["kind"], "sumo_network": network.params,
                    "sumo_seed": sumo_seed, "sumo_version": binaries.version(),
                    "generator_seed": job["seed"], "generator_index": job["index"],
                    "generator_attempt": attempt, "warmup_s": job["warmup_s"],
                    "num_lane_changes": count_lane_changes(recording),
                    "num_collisions": len(recording.collisions),
                    "num_teleports": recording.teleports,
                    "vehicle_types": demand.vehicle_types,
                    "source": "sumo-libsumo"}
        try:
            scenario = build_scenario(recording, map_export.features, map_export.lane_ids,
                                      scenario_id=scenario_id,
                                      current_time_index=job["current_time_index"],
                                      extra_metadata=metadata)
        except NoEgoError as err:
            reasons.append(f"attempt {attempt}: {err}")
            continue
        touching = vehicle_overlaps(scenario)
        if touching:  # SUMO does not flag every contact (e.g. cars blocking a junction)
            reasons.append(f"attempt {attempt}: {touching} overlapping vehicle box pairs")
            continue
        return scenario
    raise NoEgoError(f"scenario {job['kind']} seed {job['seed']} index {job['index']}: no clean "
                     f"recording in {MAX_ATTEMPTS} attempts ({'; '.join(reasons)})")


def vehicle_overlaps(scenario: dict) -> int:
    """Number of (step, vehicle, vehicle) pairs whose recorded boxes intersect."""
    tracks = scenario["tracks"]
    return sum(tracks[a]["type"] == "VEHICLE" and tracks[b]["type"] == "VEHICLE"
               for _, a, b in driving_quality(scenario).overlaps)


def count_lane_changes(recording) -> int:
    """Number of steps where a vehicle moves to another lane of the same road edge."""
    changes = 0
    for log in recording.objects.values():
        lanes = log.lane_id
        for before, after in zip(lanes, lanes[1:]):
            if before != after and before and not before.startswith(":") and (
                    before.rsplit("_", 1)[0] == after.rsplit("_", 1)[0]):
                changes += 1
    return changes


def _generate_one(job: dict, out_dir: str) -> dict:
    """Simulate one job and write its pickle; return its index.json entry."""
    with tempfile.TemporaryDirectory(prefix="dtpp_sumo_") as work:
        scenario = simulate_scenario(job, Path(work))
    data = pickle.dumps(scenario, protocol=4)
    name = f"sd_sumo_{job['kind']}_{job['seed']}_{job['index']:04d}.pkl"
    _write_atomic(Path(out_dir) / name, data)
    return {"file": name, "scenario_id": scenario["id"], "kind": job["kind"],
            "length": scenario["length"], "num_tracks": len(scenario["tracks"]),
            "num_map_features": len(scenario["map_features"]),
            "num_traffic_lights": len(scenario["dynamic_map_states"]),
            "sdc_id": scenario["metadata"]["sdc_id"], "bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest()}


def _write_atomic(path: Path, data: bytes) -> None:
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_bytes(data)
    os.replace(temporary, path)
