"""A trained planner as a small folder: the parameters and the config, nothing of training.

    python -m train.export --workdir runs/cpu --out checkpoints/dtpp-cpu \
        --command "python -m train.train ..." --data "data/sumo-train,data/real-sn"

Layout of an exported folder:
  params.msgpack   the model parameters (flax.serialization msgpack of numpy arrays, f32)
  config.json      the full Config they were trained with (dtpp_jax.config.to_dict); with
                   --auto-numerics its model.compute_dtype and model.kernels are "auto", chosen
                   by the machine that loads it (as the `cpu` preset does)
  training.json    step, minutes, the training command, the data folders and their sample
                   counts

`train.evaluate` and `train.closed_loop` read such a folder wherever they read a training
workdir (`--checkpoint`); with no `--checkpoint` the DTPP planners use SHIPPED, and say so.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from dtpp_jax.model.api import param_shapes
from dtpp_jax.model.kernels import resolve_config
from dtpp_jax.config import Config, from_dict, to_dict
from train import checkpoint

PARAMS_FILE, CONFIG_FILE, TRAINING_FILE = "params.msgpack", "config.json", "training.json"
SHIPPED = Path(__file__).resolve().parent.parent / "checkpoints" / "dtpp-cpu"


def is_exported(directory) -> bool:
    """True when `directory` holds an exported planner (params.msgpack + config.json)."""
    return (Path(directory) / PARAMS_FILE).is_file() and (Path(directory) / CONFIG_FILE).is_file()


def export(params, cfg: Config, out_dir, training: dict, *, machine_numerics: bool = False
           ) -> Path:
    """Write params (the model.init_params pytree), cfg and the `training` record to out_dir.
    machine_numerics: store model.compute_dtype and model.kernels as "auto", so that the
    machine that loads the planner chooses them (the parameters are f32 either way)."""
    if machine_numerics:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(
            cfg.model, compute_dtype="auto", kernels="auto"))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    arrays = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32)
                                    if np.issubdtype(np.asarray(x).dtype, np.floating)
                                    else np.asarray(x), params)
    (out / PARAMS_FILE).write_bytes(serialization.msgpack_serialize(
        serialization.to_state_dict(arrays)))
    (out / CONFIG_FILE).write_text(json.dumps(to_dict(cfg), indent=2))
    (out / TRAINING_FILE).write_text(json.dumps(training, indent=2))
    return out


def load_exported(directory) -> tuple[object, Config]:
    """(params, cfg) of an exported folder. The arrays are checked against the shapes that
    the stored config's model has (model.api.param_shapes): a mismatch names the file and the leaf."""
    folder = Path(directory)
    cfg = resolve_config(from_dict(json.loads((folder / CONFIG_FILE).read_text())))
    target = param_shapes(cfg)
    stored = serialization.msgpack_restore((folder / PARAMS_FILE).read_bytes())
    flat_target = dict(_flat(target))
    flat_stored = dict(_flat(stored))
    if flat_target.keys() != flat_stored.keys():
        missing = sorted(flat_target.keys() - flat_stored.keys())[:3]
        extra = sorted(flat_stored.keys() - flat_target.keys())[:3]
        raise ValueError(f"{folder / PARAMS_FILE}: parameters do not match {CONFIG_FILE}'s model "
                         f"(missing {missing}, unexpected {extra})")
    for key, leaf in flat_target.items():
        if tuple(flat_stored[key].shape) != tuple(leaf.shape):
            raise ValueError(f"{folder / PARAMS_FILE}: {key} has shape "
                             f"{tuple(flat_stored[key].shape)}, expected {tuple(leaf.shape)}")
    params = serialization.from_state_dict(target, stored)
    params = jax.tree_util.tree_map(lambda t, x: np.asarray(x, t.dtype), target, params)
    return params, cfg


def _flat(tree) -> list[tuple[str, object]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [("/".join(str(getattr(k, "key", k)) for k in path), leaf) for path, leaf in leaves]


def main(argv=None) -> None:
    from train.cli_common import load_params

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, help="training workdir (latest checkpoint)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--command", default="", help="the training command, recorded")
    parser.add_argument("--data", default="", help="the training data folders, recorded")
    parser.add_argument("--note", default="")
    parser.add_argument("--auto-numerics", action="store_true",
                        help="store compute_dtype and kernels as 'auto' (the loading machine "
                             "chooses them) instead of what the training machine resolved")
    args = parser.parse_args(argv)
    params, cfg = load_params(args.workdir)
    folder = Path(args.workdir) / "checkpoints"
    record = checkpoint.read_record(folder)
    training = {"step": checkpoint.latest_step(checkpoint.manager(folder)),
                "command": args.command, "data": args.data.split(",") if args.data else [],
                "data_index_samples": _sample_counts(record.get("data_index", {})),
                "minutes": training_minutes(Path(args.workdir) / "metrics.jsonl"),
                "note": args.note, "trained_numerics": {"compute_dtype": cfg.model.compute_dtype,
                                                        "kernels": cfg.model.kernels}}
    out = export(params, cfg, args.out, training, machine_numerics=args.auto_numerics)
    size = sum(f.stat().st_size for f in out.iterdir())
    print(f"exported step {training['step']} of {args.workdir} to {out} ({size / 1e6:.1f} MB)")


def training_minutes(metrics_path: Path) -> float | None:
    """Wall minutes from the first to the last row of a training metrics.jsonl (None when
    absent): the training time, without the compilation before the first logged step."""
    if not metrics_path.is_file():
        return None
    times = [json.loads(line)["time"] for line in metrics_path.read_text().splitlines() if line]
    return round((max(times) - min(times)) / 60.0, 1) if times else None


def _sample_counts(index: dict) -> dict:
    if "sources" in index:
        return {name: sub.get("samples", {}) for name, sub in index["sources"].items()}
    return index.get("samples", {})


if __name__ == "__main__":
    main()
