"""Lane-centreline paths of the reactive (IDM) agents, chosen once at t0 (host side, numpy).

For each vehicle present at t0 in a SimScenario (world frame, metres, radians):
- its lane: the world lane point nearest the vehicle's box centre among points within the
  lane's half width there (SimScenario.lane_half_widths; at most MATCH_DISTANCE_M) whose
  segment heads within MATCH_HEADING_RAD of the vehicle's heading: a vehicle must be IN a
  lane, as nuPlan's IDM agents are, so a car parked beside the lane is not pulled onto its
  centreline (where its box could overlap the ego);
- the path starts BACK_M behind the vehicle's projection on that lane (so its arc length s
  starts positive), runs along the lane, then along successors chosen as the straightest
  (smallest heading change at the joint, no lane twice), and is resampled every `spacing` m
  by arc length to a fixed S samples; past the last lane it runs straight on along the last
  heading (samples marked with lane -1);
- a vehicle with no such lane keeps a straight path along its heading, with its current speed
  as IDM target speed (>= MIN_TARGET_SPEED_MPS: a parked car off the lanes stays parked);
  on a lane the target is the lane's speed limit (0 = unknown: IDM's default applies).
The IDM agents are the `max_agents` vehicles nearest to the ego at t0; other objects replay
their log. `sample_lane` lets the simulator mark red-light path samples at every step.
"""
from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np
from flax import struct

from dtpp_jax.data.polylines import turn_between
from dtpp_jax.geometry import wrap_angle
from dtpp_jax.sim.idm import AgentPaths
from dtpp_jax.sim.world import NO_LANE, SimScenario

MATCH_DISTANCE_M = 2.0  # box centre to lane centre line, at most (and within the half width)
MATCH_HEADING_RAD = np.pi / 4
BACK_M = 5.0  # the path starts this far behind the vehicle
MIN_TARGET_SPEED_MPS = 0.1
DEFAULT_MAX_AGENTS = 32  # M
DEFAULT_SAMPLES = 100  # S: 200 m (the leader search scans every sample: cost ~ S)
DEFAULT_SPACING_M = 2.0


@struct.dataclass
class ReactiveAgents:
    """The IDM agents of one scenario. M agent slots, S path samples.

    Fields:
      rows: (M,) int32 object row in the SimScenario (-1 padding).
      present: (M,) bool, a real agent (a vehicle observed at t0).
      on_lane: (M,) bool, its path follows lanes (False: straight along its heading).
      sample_lane: (M, S) int32 world lane row under each path sample (-1: straight part).
      paths: AgentPaths with points (M, S, 3) x, y, heading; valid (M, S); length, width,
        speed_limit (M,) (m, m/s; padding rows: all invalid).
    """

    rows: Any
    present: Any
    on_lane: Any
    sample_lane: Any
    paths: AgentPaths


def reactive_agents(world: SimScenario, *, max_agents: int = DEFAULT_MAX_AGENTS,
                    samples: int = DEFAULT_SAMPLES, spacing: float = DEFAULT_SPACING_M
                    ) -> ReactiveAgents:
    """Lane paths (module docstring) of the vehicles present at t0 of one unbatched world.

    Raises ValueError for a batched world or non-positive sizes.
    """
    if np.ndim(world.ego_log) != 2:
        raise ValueError(f"reactive_agents: world.ego_log has shape {np.shape(world.ego_log)}, "
                         "expected (T, 7): pass one unbatched SimScenario")
    if max_agents < 1 or samples < 2 or spacing <= 0:
        raise ValueError(f"reactive_agents: max_agents={max_agents} (>= 1), samples={samples} "
                         f"(>= 2), spacing={spacing} (> 0) out of range")
    t0 = int(world.t0_index)
    objects = np.asarray(world.objects, np.float64)
    vehicles = (np.asarray(world.objects_valid)[:, t0] & (np.asarray(world.object_types)[:, 0] > 0)
                & ~np.asarray(world.objects_static))
    ego_xy = np.asarray(world.ego_center, np.float64)[t0, :2]
    rows = np.flatnonzero(vehicles)
    rows = rows[np.argsort(np.linalg.norm(objects[rows, t0, :2] - ego_xy, axis=1),
                           kind="stable")[:max_agents]]
    lanes = _LaneTable(world)
    out = _empty(max_agents, samples)
    for slot, row in enumerate(rows):
        state = objects[row, t0]
        line, lane_of, limit, on_lane = _agent_line(state, lanes, samples * spacing + BACK_M)
        xy, lane = _resample(line, lane_of, samples, spacing)
        out["rows"][slot], out["present"][slot], out["on_lane"][slot] = row, True, on_lane
        out["points"][slot] = np.concatenate([xy, _headings(xy)[:, None]], axis=1)
        out["valid"][slot], out["sample_lane"][slot] = True, lane
        out["length"][slot], out["width"][slot] = state[5], state[6]
        out["speed_limit"][slot] = limit if on_lane else max(
            float(np.hypot(state[3], state[4])), MIN_TARGET_SPEED_MPS)
    paths = AgentPaths(points=out["points"].astype(np.float32), valid=out["valid"],
                       length=out["length"].astype(np.float32),
                       width=out["width"].astype(np.float32),
                       speed_limit=out["speed_limit"].astype(np.float32))
    return ReactiveAgents(rows=out["rows"], present=out["present"], on_lane=out["on_lane"],
                          sample_lane=out["sample_lane"], paths=paths)


def stack_reactive_agents(items: Sequence[ReactiveAgents]) -> ReactiveAgents:
    """Stack equal-sized ReactiveAgents into one with a leading [B] axis."""
    if not items:
        raise ValueError("stack_reactive_agents: empty list")
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


# ------------------------------------------------------------------------------ helpers


class _LaneTable:
    """The world's lanes as numpy lists (valid prefix of each row), successors as rows."""

    def __init__(self, world: SimScenario):
        valid = np.asarray(world.lanes_valid)
        lanes = np.asarray(world.lanes, np.float64)
        self.lines = [lanes[k, valid[k], :2] for k in range(len(valid))]
        widths = np.asarray(world.lane_half_widths, np.float64)
        half = [widths[k, valid[k]] for k in range(len(valid))]
        self.successors = [[int(j) for j in row if j != NO_LANE]
                           for row in np.asarray(world.lane_successors)]
        limit = np.asarray(world.lane_speed_limit, np.float64)
        self.speed_limit = np.where(np.asarray(world.lane_speed_limit_valid), limit, 0.0)
        usable = [k for k, line in enumerate(self.lines) if len(line) >= 2]
        self.segment_lane = np.concatenate([np.full(len(self.lines[k]) - 1, k) for k in usable]
                                           ) if usable else np.zeros((0,), int)
        self.segment_index = np.concatenate([np.arange(len(self.lines[k]) - 1) for k in usable]
                                            ) if usable else np.zeros((0,), int)
        self.starts = np.concatenate([self.lines[k][:-1] for k in usable]) if usable else \
            np.zeros((0, 2))
        self.deltas = np.concatenate([np.diff(self.lines[k], axis=0) for k in usable]) if usable \
            else np.zeros((0, 2))
        # A segment's match radius: the lane's half width at its first point, capped.
        self.match_radius = np.minimum(np.concatenate([half[k][:-1] for k in usable]),
                                       MATCH_DISTANCE_M) if usable else np.zeros((0,))


def _agent_line(state: np.ndarray, lanes: _LaneTable, reach: float
                ) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """Polyline (K, 2) from BACK_M behind the vehicle on, the lane row of each segment (K-1,),
    the start lane's speed limit (0 unknown) and whether a lane was found."""
    xy, heading = state[:2], state[2]
    match = _match_lane(xy, heading, lanes)
    direction = np.array([np.cos(heading), np.sin(heading)])
    if match is None:
        line = np.stack([xy - BACK_M * direction, xy + reach * direction])
        return line, np.array([NO_LANE]), 0.0, False
    lane, segment, foot = match
    line = lanes.lines[lane]
    back = _point_behind(line, segment, foot, BACK_M)
    pieces, owners = [np.concatenate([back, [foot], line[segment + 1:]])], []
    owners.append(np.full(len(pieces[0]) - 1, lane))
    length = _length(pieces[0])
    visited, current = {lane}, lane
    while length < reach:
        options = [j for j in lanes.successors[current] if j not in visited
                   and len(lanes.lines[j]) >= 2]
        if not options:
            break
        current = min(options, key=lambda j: abs(turn_between(lanes.lines[current], lanes.lines[j])))
        visited.add(current)
        # The successor starts where its predecessor ends: join its points on.
        joint = np.concatenate([pieces[-1][-1:], lanes.lines[current]])
        pieces.append(joint[1:])
        owners.append(np.full(len(joint) - 1, current))
        length += _length(joint)
    line, owner = np.concatenate(pieces), np.concatenate(owners)
    line, owner = _drop_repeats(line, owner)
    return line, owner, float(lanes.speed_limit[lane]), True


def _match_lane(xy: np.ndarray, heading: float, lanes: _LaneTable
                ) -> tuple[int, int, np.ndarray] | None:
    """(lane row, segment, foot point (2,)) of the nearest aligned lane segment, or None."""
    if len(lanes.starts) == 0:
        return None
    length_sq = np.maximum(np.sum(lanes.deltas ** 2, axis=1), 1e-12)
    t = np.clip(np.sum((xy - lanes.starts) * lanes.deltas, axis=1) / length_sq, 0.0, 1.0)
    foot = lanes.starts + t[:, None] * lanes.deltas
    distance = np.linalg.norm(foot - xy, axis=1)
    turn = np.abs(wrap_angle(np.arctan2(lanes.deltas[:, 1], lanes.deltas[:, 0]) - heading))
    distance = np.where((turn <= MATCH_HEADING_RAD) & (distance <= lanes.match_radius),
                        distance, np.inf)
    best = int(np.argmin(distance))
    if not np.isfinite(distance[best]):
        return None
    return int(lanes.segment_lane[best]), int(lanes.segment_index[best]), foot[best]


def _point_behind(line: np.ndarray, segment: int, foot: np.ndarray, distance: float
                  ) -> np.ndarray:
    """(1, 2): the point `distance` m behind `foot` along the line (straight before its start)."""
    points = np.concatenate([line[: segment + 1], [foot]])[::-1]  # from the foot backwards
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    if travelled[-1] >= distance:
        k = int(np.searchsorted(travelled, distance) - 1)
        frac = (distance - travelled[k]) / max(steps[k], 1e-9)
        return (points[k] + frac * (points[k + 1] - points[k]))[None]
    first = line[1] - line[0] if len(line) >= 2 else np.array([1.0, 0.0])
    first = first / max(np.linalg.norm(first), 1e-9)
    return (points[-1] - (distance - travelled[-1]) * first)[None]


def _resample(line: np.ndarray, owner: np.ndarray, samples: int, spacing: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(S, 2) points every `spacing` m along a polyline (K, 2) (straight on past its end)
    and the lane row (S,) under each (-1 on the straight continuation)."""
    steps = np.linalg.norm(np.diff(line, axis=0), axis=1)
    along = np.concatenate([[0.0], np.cumsum(steps)])
    targets = np.arange(samples) * spacing
    segment = np.clip(np.searchsorted(along, targets, side="right") - 1, 0, len(steps) - 1)
    frac = (targets - along[segment]) / np.maximum(steps[segment], 1e-9)
    xy = line[segment] + frac[:, None] * (line[segment + 1] - line[segment])
    lane = np.where(targets <= along[-1], owner[segment], NO_LANE)
    return xy, lane.astype(np.int32)


def _drop_repeats(line: np.ndarray, owner: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove zero-length segments (they carry no direction)."""
    keep = np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6
    return np.concatenate([line[:1], line[1:][keep]]), owner[keep]


def _headings(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([heading, heading[-1:]])


def _length(line: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(line, axis=0), axis=1)))


def _empty(count: int, samples: int) -> dict[str, np.ndarray]:
    return {"rows": np.full((count,), -1, np.int32), "present": np.zeros((count,), bool),
            "on_lane": np.zeros((count,), bool),
            "sample_lane": np.full((count, samples), NO_LANE, np.int32),
            "points": np.zeros((count, samples, 3)), "valid": np.zeros((count, samples), bool),
            "length": np.zeros((count,)), "width": np.zeros((count,)),
            "speed_limit": np.zeros((count,))}
