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
    _check_shapes(mngr, step, abstract_state)
    target = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, abstract_state)
    restored = mngr.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(target), record=ocp.args.JsonRestore()))
    return restored["state"], dict(restored["record"])


def read_record(directory: str | os.PathLike, step: int | None = None) -> dict:
    """The JSON record of a checkpoint (config, data index) without restoring arrays."""
    mngr = manager(directory)
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"{directory}: no checkpoint found")
    return dict(mngr.restore(step, args=ocp.args.Composite(record=ocp.args.JsonRestore()))["record"])


def _check_shapes(mngr: ocp.CheckpointManager, step: int, abstract_state: Any) -> None:
    try:
        meta = mngr.item_metadata(step)
        stored = meta["state"] if "state" in meta else None
    except Exception:  # metadata unavailable: orbax's own restore check still applies
        return
    if stored is None:
        return
    want = {jax.tree_util.keystr(p): tuple(v.shape)
            for p, v in jax.tree_util.tree_flatten_with_path(abstract_state)[0]}
    have = {}
    for p, v in jax.tree_util.tree_flatten_with_path(stored)[0]:
        shape = getattr(v, "shape", None)
        if shape is not None:
            have[jax.tree_util.keystr(p)] = tuple(shape)
    missing = sorted(set(want) - set(have))
    extra = sorted(set(have) - set(want))
    wrong = sorted(k for k in set(want) & set(have) if want[k] != have[k])
    if missing or extra or wrong:
        details = [f"missing {missing[:3]}" if missing else "",
                   f"unexpected {extra[:3]}" if extra else "",
                   "shape " + "; ".join(f"{k}: checkpoint {have[k]} vs model {want[k]}"
                                        for k in wrong[:3]) if wrong else ""]
        raise CheckpointMismatchError(
            f"{mngr.directory} step {step}: checkpoint does not match the model "
            f"({', '.join(d for d in details if d)}); was it written with another config?")


def to_numpy(tree: Any) -> Any:
    return jax.tree_util.tree_map(np.asarray, tree)
