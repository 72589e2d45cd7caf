"""Checkpoints with orbax-checkpoint (the only module that touches orbax).

A checkpoint holds the training state pytree (params, optimizer state, step, key) and a JSON
record (the config, the data-set index, loader position). Orbax writes each step into a
temporary folder and renames it when complete, so a kill at any moment leaves the last
complete checkpoint usable. Restores go against a `jax.eval_shape` structure: a checkpoint
of a different model shape is refused with a clear error.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointMismatchError(ValueError):
    """The checkpoint's arrays do not match the model being restored."""


def manager(directory: str | os.PathLike, *, max_to_keep: int = 3) -> ocp.CheckpointManager:
    """A checkpoint manager over `directory` (created if needed)."""
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(Path(directory).absolute(), options=options)


def save(mngr: ocp.CheckpointManager, step: int, state: Any, record: dict) -> None:
    """Save `state` (a pytree of arrays) and `record` (JSON-able) at `step`; blocks until done."""
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                            record=ocp.args.JsonSave(record)), force=True)
    mngr.wait_until_finished()


def latest_step(mngr: ocp.CheckpointManager) -> int | None:
    return mngr.latest_step()


def restore(mngr: ocp.CheckpointManager, abstract_state: Any,
            step: int | None = None) -> tuple[Any, dict]:
    """Restore (state, record) at `step` (default: latest) against `abstract_state`.

    abstract_state: the structure from jax.eval_shape of the state initialiser.
    Raises FileNotFoundError when there is no checkpoint, CheckpointMismatchError when the
    stored shapes differ from `abstract_state`.
    """
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{mngr.directory}: no checkpoint to restore")
    target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract_state)
    try:
        restored = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(target), record=ocp.args.JsonRestore()))
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointMismatchError(
            f"{mngr.directory} step {step}: checkpoint does not match the model being "
            f"restored (was it written with another config?): {err}") from err
    return restored["state"], dict(restored["record"])


def read_record(directory: str | os.PathLike, step: int | None = None) -> dict:
    """The JSON record of a checkpoint (config, data index) without restoring arrays."""
    mngr = manager(directory)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{directory}: no checkpoint found")
    return dict(mngr.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"])


def to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)
