"""Lane connectivity of ScenarioNet maps: recorded successor links, or links rebuilt from
geometry (dtpp_jax.data.polylines.geometric_successors) where a map records none, and a measure
of how well the rebuilt links match recorded ones.

Native Waymo lanes carry `entry_lanes` / `exit_lanes` (int feature ids); converted Waymo and
nuScenes lanes carry none (or empty lists). Successors are `successors[i] = [j, ...]`, indices
into one list of lanes.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from dtpp_jax.data.polylines import geometric_successors


def recorded_successors(lane_ids: Sequence[str], exit_lanes: Sequence[Sequence],
                        entry_lanes: Sequence[Sequence] | None = None) -> list[list[int]]:
    """Successors from recorded links, as indices into `lane_ids`.

    Args:
      lane_ids: L lane ids (str).
      exit_lanes: per lane, the ids (int or str) of the lanes it leads into.
      entry_lanes: per lane, the ids of the lanes leading into it (added as reverse links).
    Returns: L ascending lists. Links to ids not in `lane_ids` (lanes left out, other map
    layers) and self links are dropped.
    """
    if len(exit_lanes) != len(lane_ids) or (entry_lanes is not None
                                            and len(entry_lanes) != len(lane_ids)):
        raise ValueError(f"exit/entry lists must have one entry per lane ({len(lane_ids)})")
    index = {str(lane_id): i for i, lane_id in enumerate(lane_ids)}
    linked: list[set[int]] = [set() for _ in lane_ids]
    for i, exits in enumerate(exit_lanes):
        linked[i].update(index[str(e)] for e in exits if str(e) in index)
    for j, entries in enumerate(entry_lanes or ()):
        for e in entries:
            if str(e) in index:
                linked[index[str(e)]].add(j)
    return [sorted(s - {i}) for i, s in enumerate(linked)]


def has_recorded_links(features: Sequence[Mapping]) -> bool:
    """True when any lane feature lists an entry or exit lane."""
    return any(f.get("exit_lanes") or f.get("entry_lanes") for f in features)


def lane_successors(lane_ids: Sequence[str], features: Sequence[Mapping],
                    polylines: Sequence[np.ndarray]) -> tuple[list[list[int]], bool]:
    """Successors of L lanes (their ids, feature dicts, (N_i, 2) centre lines) and whether
    they are recorded (True) or rebuilt from geometry (False)."""
    if has_recorded_links(features):
        return recorded_successors(lane_ids, [f.get("exit_lanes") or [] for f in features],
                                   [f.get("entry_lanes") or [] for f in features]), True
    return geometric_successors(polylines), False


def link_precision_recall(predicted: Sequence[Sequence[int]],
                          truth: Sequence[Sequence[int]]) -> dict[str, float]:
    """Precision and recall of predicted successor links against true ones (same lane order).

    Returns {'precision', 'recall', 'true_positive', 'predicted', 'truth'}; precision (recall)
    is 1.0 when nothing is predicted (nothing is true).
    """
    if len(predicted) != len(truth):
        raise ValueError(f"successor lists cover {len(predicted)} and {len(truth)} lanes; "
                         f"expected the same lanes")
    pred = {(i, j) for i, js in enumerate(predicted) for j in js}
    true = {(i, j) for i, js in enumerate(truth) for j in js}
    hits = len(pred & true)
    return {"precision": hits / len(pred) if pred else 1.0,
            "recall": hits / len(true) if true else 1.0,
            "true_positive": float(hits), "predicted": float(len(pred)), "truth": float(len(true))}
