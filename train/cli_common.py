"""What the evaluation programs share: the config with its --set overrides, the planners'
parameters from a checkpoint and the ego-test arguments (train.evaluate, train.closed_loop)."""
from __future__ import annotations

import argparse
from pathlib import Path

import jax

from dtpp_jax import model
import configs
from dtpp_jax.config import Config, from_dict, replace
from dtpp_jax.training.optim import make_optimizer
from train import checkpoint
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
    """(params, cfg) from a training workdir or its checkpoints/ folder (latest step)."""
    folder = Path(checkpoint_dir)
    if (folder / "checkpoints").is_dir():
        folder = folder / "checkpoints"
    record = checkpoint.read_record(folder)
    cfg = cfg or from_dict(record["config"])
    optimizer = make_optimizer(cfg.optim, 1)
    state, _ = checkpoint.restore(checkpoint.manager(folder), abstract_state(cfg, optimizer))
    return state["params"], cfg


def planner_params(cfg: Config, checkpoint_dir: str | None, planners) -> tuple[object, str]:
    """(params, origin) for the DTPP planners: the checkpoint, else untrained init."""
    if not any(p in NEEDS_PARAMS for p in planners):
        return None, "none"
    if checkpoint_dir:
        params, _ = load_params(checkpoint_dir, cfg)
        return params, f"checkpoint {checkpoint_dir}"
    return model.init_params(jax.random.PRNGKey(cfg.seed), cfg), "UNTRAINED (model.init_params)"


def add_ego_arguments(parser: argparse.ArgumentParser) -> None:
    """--ego, --max-egos and --tests: which recorded vehicles are the ego-tests."""
    parser.add_argument("--ego", default="sdc", choices=EGO_MODES,
                        help="the recorded SDC only, or every eligible recorded vehicle")
    parser.add_argument("--max-egos", type=int, default=8,
                        help="with --ego vehicles: at most this many ego-tests per scenario "
                             "(0 = all)")
    parser.add_argument("--tests", help="a benchmark list (python -m train.benchmark): run "
                                        "exactly its ego-tests, inputs relative to --data")
