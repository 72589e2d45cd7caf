"""What the evaluation programs share: the config with its --set overrides, the planners'
parameters from a checkpoint and the ego-test arguments (train.evaluate, train.closed_loop)."""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import jax

from dtpp_jax import model
import configs
from dtpp_jax.config import Config, from_dict, replace
from dtpp_jax.training.optim import make_optimizer
from train import checkpoint
from train.export import SHIPPED, is_exported, load_exported
from train.train import abstract_state, parse_overrides

NEEDS_PARAMS = ("dtpp", "dtpp_no_prune", "tpp")  # planners that read model parameters
EGO_MODES = ("sdc", "vehicles")


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """--config (a preset) and --set KEY=VALUE overrides of any of its sections."""
    parser.add_argument("--config", default="cpu", help="used when no checkpoint is given")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, e.g. --set sim.tracker.lateral_r=2 (repeatable)")


def config_from_args(args: argparse.Namespace) -> Config:
    """The --config preset with the --set overrides applied."""
    return replace(configs.load(args.config), **parse_overrides(args.set))


def load_params(checkpoint_dir: str, cfg: Config | None = None):
    """(params, cfg) from a training workdir, its checkpoints/ folder (latest step) or an
    exported folder (train.export). The model and scene sections always come from the
    checkpoint's saved config, since the parameters and input shapes depend on them; the
    other sections come from `cfg` when one is given (evaluation settings, --set)."""
    folder = Path(checkpoint_dir)
    if is_exported(folder):
        params, saved = load_exported(folder)
    else:
        if (folder / "checkpoints").is_dir():
            folder = folder / "checkpoints"
        saved = from_dict(checkpoint.read_record(folder)["config"])
        optimizer = make_optimizer(saved.optim, 1)
        state, _ = checkpoint.restore(checkpoint.manager(folder), abstract_state(saved, optimizer))
        params = state["params"]
    if cfg is None:
        return params, saved
    return params, dataclasses.replace(cfg, model=saved.model, scene=saved.scene)


def planner_params(cfg: Config, checkpoint_dir: str | None, planners
                   ) -> tuple[object, str, Config]:
    """(params, origin, cfg) for the DTPP planners: the checkpoint's parameters, else the
    shipped checkpoint's (train.export.SHIPPED), else untrained init. cfg is the given config
    with the checkpoint's model and scene sections (load_params)."""
    if not any(p in NEEDS_PARAMS for p in planners):
        return None, "none", cfg
    if not checkpoint_dir and is_exported(SHIPPED):
        print(f"no --checkpoint given: the DTPP planners use the shipped checkpoint {SHIPPED}")
        checkpoint_dir = str(SHIPPED)
        origin = f"shipped checkpoint {SHIPPED.parent.name}/{SHIPPED.name}"
    else:
        origin = f"checkpoint {checkpoint_dir}"
    if checkpoint_dir:
        params, cfg = load_params(checkpoint_dir, cfg)
        return params, origin, cfg
    return model.init_params(jax.random.PRNGKey(cfg.seed), cfg), "UNTRAINED (model.init_params)", cfg


def add_ego_arguments(parser: argparse.ArgumentParser) -> None:
    """--ego, --max-egos and --tests: which recorded vehicles are the ego-tests."""
    parser.add_argument("--ego", default="sdc", choices=EGO_MODES,
                        help="the recorded SDC only, or every eligible recorded vehicle")
    parser.add_argument("--max-egos", type=int, default=8,
                        help="with --ego vehicles: at most this many ego-tests per scenario "
                             "(0 = all)")
    parser.add_argument("--tests", help="a benchmark list (python -m train.benchmark): run "
                                        "exactly its ego-tests, inputs relative to --data")
