"""Road networks of several kinds, built with SUMO's own netgenerate / netconvert.

Kinds (each randomised by the caller's numpy Generator):
  grid_tls       signalised grid (2-3 x 2-3 junctions, 1-2 lanes, turn lanes), sidewalks, crossings
  spider_unsig   unsignalised spider web (4-6 arms; priority / right-before-left / all-way stop)
  arterial       multi-lane urban arterial (2-3 lanes per direction) with side streets,
                 mixed signalised / priority junctions, sidewalks, crossings
  merge          one-way motorway with an on-ramp (acceleration lane), a lane drop and an off-ramp
  roundabout     single- or two-lane roundabout (30-40 m radius) with 3-5 two-way arms,
                 wide entry / exit curves, sidewalks, crossings
All coordinates are metres in SUMO's network frame (x east, y north).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from dtpp_jax.data.sumo.binaries import run_tool

KINDS = ("grid_tls", "spider_unsig", "arterial", "merge", "roundabout")
# Kinds whose network has sidewalks (and therefore pedestrians and crossings).
PEDESTRIAN_KINDS = frozenset({"grid_tls", "spider_unsig", "arterial", "roundabout"})

# Junction turns: SUMO caps each path's speed at an average lateral acceleration (m/s^2);
# its default 5.5 is beyond a comfortable driver, so careful drivers turn at this one.
TURN_LATERAL_ACCEL = 2.0
# Options every network shares: no U-turns, right-hand traffic, smooth and wide junction paths
# (internal-link-detail points per curve), comfortable turn speeds, quiet, deterministic.
# Corner radius (m) of junctions: paths a 5 m car follows with a comfortable steering angle.
JUNCTION_RADIUS_M = 9.0
ROUNDABOUT_JUNCTION_RADIUS_M = 16.0  # entries and exits: wide deflection curves
_COMMON_OPTIONS = ["--no-turnarounds", "true", "--junctions.internal-link-detail", "12",
                   "--junctions.limit-turn-speed", f"{TURN_LATERAL_ACCEL}",
                   "--default.junctions.radius", f"{JUNCTION_RADIUS_M}",
                   "--no-warnings", "true", "--xml-validation", "never"]
_PEDESTRIAN_OPTIONS = ["--sidewalks.guess", "true", "--sidewalks.guess.max-speed", "17.0",
                       "--crossings.guess", "true", "--walkingareas", "true"]


@dataclasses.dataclass(frozen=True)
class BuiltNetwork:
    """A network on disk: `net_file` (.net.xml), its kind, whether it has sidewalks, its knobs."""

    net_file: Path
    kind: str
    has_sidewalks: bool
    params: dict


def build_network(kind: str, rng: np.random.Generator, work_dir: Path) -> BuiltNetwork:
    """Build one randomised network of `kind` (one of KINDS) into `work_dir`.

    Raises ValueError for an unknown kind, SumoToolError when a SUMO tool fails.
    """
    builders = {"grid_tls": _grid_tls, "spider_unsig": _spider_unsig, "arterial": _arterial,
                "merge": _merge, "roundabout": _roundabout}
    if kind not in builders:
        raise ValueError(f"unknown SUMO network kind {kind!r}; expected one of {KINDS}")
    work_dir.mkdir(parents=True, exist_ok=True)
    net_file = work_dir / f"{kind}.net.xml"
    params = builders[kind](rng, work_dir, net_file)
    return BuiltNetwork(net_file=net_file, kind=kind, has_sidewalks=kind in PEDESTRIAN_KINDS,
                        params=params)


def _grid_tls(rng: np.random.Generator, work_dir: Path, net_file: Path) -> dict:
    params = {"x_number": int(rng.integers(2, 4)), "y_number": int(rng.integers(2, 4)),
              "block_m": float(np.round(rng.uniform(110.0, 160.0), 1)),
              "lanes": int(rng.choice([1, 2, 2])), "speed": float(rng.choice([11.11, 13.89])),
              "cycle_s": int(rng.choice([60, 75, 90]))}
    run_tool("netgenerate", [
        "--grid", "--grid.x-number", str(params["x_number"]),
        "--grid.y-number", str(params["y_number"]), "--grid.length", str(params["block_m"]),
        "--grid.attach-length", "100", "--default.lanenumber", str(params["lanes"]),
        "--default.speed", str(params["speed"]), "--turn-lanes", "1",
        "--turn-lanes.length", "30", "--tls.guess", "true",
        "--tls.cycle.time", str(params["cycle_s"]), *_PEDESTRIAN_OPTIONS, *_COMMON_OPTIONS,
        "-o", str(net_file)], cwd=work_dir)
    return params


def _spider_unsig(rng: np.random.Generator, work_dir: Path, net_file: Path) -> dict:
    params = {"arms": int(rng.integers(4, 7)), "circles": 2,
              "radius_m": float(np.round(rng.uniform(70.0, 110.0), 1)),
              "junction_type": str(rng.choice(["priority", "right_before_left", "allway_stop"])),
              "speed": float(rng.choice([8.33, 11.11, 13.89]))}
    run_tool("netgenerate", [
        "--spider", "--spider.arm-number", str(params["arms"]),
        "--spider.circle-number", str(params["circles"]),
        "--spider.space-radius", str(params["radius_m"]), "--spider.attach-length", "80",
        "--spider.omit-center", "true",
        "--default.lanenumber", "1", "--default.speed", str(params["speed"]),
        "--default-junction-type", params["junction_type"], "--tls.guess", "false",
        *_PEDESTRIAN_OPTIONS, *_COMMON_OPTIONS, "-o", str(net_file)], cwd=work_dir)
    return params


def _arterial(rng: np.random.Generator, work_dir: Path, net_file: Path) -> dict:
    num_junctions = int(rng.integers(2, 4))
    spacing = float(np.round(rng.uniform(180.0, 260.0), 1))
    params = {"junctions": num_junctions, "spacing_m": spacing,
              "lanes": int(rng.integers(2, 4)), "speed": float(rng.choice([13.89, 16.67])),
              "signalised": [bool(rng.random() < 0.6) for _ in range(num_junctions)]}
    nodes = [("W", -250.0, 0.0, "priority")]
    edges = []
    previous = "W"
    for index in range(num_junctions):
        name, x = f"J{index}", index * spacing
        nodes.append((name, x, 0.0, "traffic_light" if params["signalised"][index] else "priority"))
        for side, y in (("N", 110.0), ("S", -110.0)):
            nodes.append((f"{side}{index}", x, y, "priority"))
            edges += _two_way(f"{side}{index}", name, 1, 11.11, priority=1)
        edges += _two_way(previous, name, params["lanes"], params["speed"], priority=3)
        previous = name
    nodes.append(("E", (num_junctions - 1) * spacing + 250.0, 0.0, "priority"))
    edges += _two_way(previous, "E", params["lanes"], params["speed"], priority=3)
    _netconvert_plain(work_dir, net_file, nodes, edges, extra=_PEDESTRIAN_OPTIONS)
    return params


def _merge(rng: np.random.Generator, work_dir: Path, net_file: Path) -> dict:
    lanes = int(rng.integers(2, 4))
    params = {"lanes": lanes, "speed": float(rng.choice([25.0, 27.78, 30.56])),
              "accel_lane_m": float(np.round(rng.uniform(150.0, 250.0), 1)),
              "ramp_speed": float(rng.choice([16.67, 19.44, 22.22]))}
    merge_x, drop_x = 400.0, 400.0 + params["accel_lane_m"]
    exit_x = drop_x + 300.0
    nodes = [("A", 0.0, 0.0, "priority"), ("R", 150.0, -70.0, "priority"),
             ("B", merge_x, 0.0, "priority"), ("C", drop_x, 0.0, "zipper"),
             ("D", exit_x, 0.0, "priority"), ("E", exit_x + 350.0, 0.0, "priority"),
             ("X", exit_x + 220.0, -70.0, "priority")]
    ramp_shape = f"150.00,-70.00 300.00,-30.00 {merge_x:.2f},-4.00"
    off_shape = f"{exit_x:.2f},-4.00 {exit_x + 120.0:.2f},-30.00 {exit_x + 220.0:.2f},-70.00"
    edges = [("AB", "A", "B", lanes, params["speed"], 3, ""),
             ("RB", "R", "B", 1, params["ramp_speed"], 1, ramp_shape),
             ("BC", "B", "C", lanes + 1, params["speed"], 3, ""),
             ("CD", "C", "D", lanes, params["speed"], 3, ""),
             ("DE", "D", "E", lanes, params["speed"], 3, ""),
             ("DX", "D", "X", 1, params["ramp_speed"], 1, off_shape)]
    # Ramp lane -> new rightmost lane (the acceleration lane); main lanes shift one to the
    # left; the acceleration lane ends at C, so ramp traffic must change lanes before it.
    connections = [("RB", "BC", 0, 0)] + [("AB", "BC", i, i + 1) for i in range(lanes)]
    connections += [("BC", "CD", i + 1, i) for i in range(lanes)]
    connections += [("CD", "DE", i, i) for i in range(lanes)] + [("CD", "DX", 0, 0)]
    _netconvert_plain(work_dir, net_file, nodes, edges, connections=connections, extra=[])
    return params


def _roundabout(rng: np.random.Generator, work_dir: Path, net_file: Path) -> dict:
    arms = int(rng.integers(3, 6))
    params = {"arms": arms, "radius_m": float(np.round(rng.uniform(30.0, 40.0), 1)),
              "ring_lanes": int(rng.choice([1, 1, 2])), "rotation_deg": float(
                  np.round(rng.uniform(0.0, 90.0), 1)), "speed": 11.11}
    radius, arm_length = params["radius_m"], 140.0
    angles = [math.radians(params["rotation_deg"]) + 2.0 * math.pi * k / arms
              + float(rng.uniform(-0.25, 0.25)) * (2.0 * math.pi / arms) for k in range(arms)]
    nodes, edges, ring = [], [], []
    for k, angle in enumerate(angles):
        nodes.append((f"r{k}", radius * math.cos(angle), radius * math.sin(angle), "priority",
                      ROUNDABOUT_JUNCTION_RADIUS_M))
        nodes.append((f"a{k}", (radius + arm_length) * math.cos(angle),
                      (radius + arm_length) * math.sin(angle), "priority"))
        edges += _two_way(f"a{k}", f"r{k}", 1, params["speed"], priority=1)
    for k in range(arms):  # counter-clockwise ring: right-hand traffic
        start, end = angles[k], angles[(k + 1) % arms] + (2.0 * math.pi if k == arms - 1 else 0.0)
        arc = np.linspace(start, end, 12)[1:-1]
        shape = " ".join(f"{radius * math.cos(a):.2f},{radius * math.sin(a):.2f}" for a in arc)
        edge_id = f"ring{k}"
        ring.append(edge_id)
        edges.append((edge_id, f"r{k}", f"r{(k + 1) % arms}", params["ring_lanes"], 8.33, 5,
                      shape))
    _netconvert_plain(work_dir, net_file, nodes, edges, roundabout=(
        [f"r{k}" for k in range(arms)], ring), extra=_PEDESTRIAN_OPTIONS)
    return params


def _two_way(a: str, b: str, lanes: int, speed: float, *, priority: int) -> list[tuple]:
    """Edges a->b and b->a as (id, from, to, lanes, speed m/s, priority, shape)."""
    return [(f"{a}_{b}", a, b, lanes, speed, priority, ""), (f"{b}_{a}", b, a, lanes, speed,
                                                            priority, "")]


def _netconvert_plain(work_dir: Path, net_file: Path, nodes: list[tuple], edges: list[tuple], *,
                      connections: list[tuple] = (), roundabout: tuple | None = None,
                      extra: list[str]) -> None:
    """Write plain-XML nodes/edges(/connections) and run netconvert on them.

    nodes: (id, x m, y m, SUMO junction type[, corner radius m]); edges: as _two_way makes.
    """
    stem = net_file.name.replace(".net.xml", "")
    node_lines = [f'    <node id="{n}" x="{x:.2f}" y="{y:.2f}" type="{t}"'
                  + (f' radius="{extra[0]:.1f}"' if extra else "") + "/>"
                  for n, x, y, t, *extra in nodes]
    edge_lines = []
    for edge_id, a, b, lanes, speed, priority, shape in edges:
        shape_attr = f' shape="{shape}"' if shape else ""
        edge_lines.append(f'    <edge id="{edge_id}" from="{a}" to="{b}" numLanes="{lanes}" '
                          f'speed="{speed:.2f}" priority="{priority}"{shape_attr}/>')
    if roundabout is not None:
        ring_nodes, ring_edges = roundabout
        edge_lines.append(f'    <roundabout nodes="{" ".join(ring_nodes)}" '
                          f'edges="{" ".join(ring_edges)}"/>')
    (work_dir / f"{stem}.nod.xml").write_text("<nodes>\n" + "\n".join(node_lines) + "\n</nodes>\n")
    (work_dir / f"{stem}.edg.xml").write_text("<edges>\n" + "\n".join(edge_lines) + "\n</edges>\n")
    args = ["--node-files", f"{stem}.nod.xml", "--edge-files", f"{stem}.edg.xml"]
    if connections:
        lines = [f'    <connection from="{f}" to="{t}" fromLane="{fl}" toLane="{tl}"/>'
                 for f, t, fl, tl in connections]
        (work_dir / f"{stem}.con.xml").write_text(
            "<connections>\n" + "\n".join(lines) + "\n</connections>\n")
        args += ["--connection-files", f"{stem}.con.xml"]
    run_tool("netconvert", [*args, "--tls.cycle.time", "80", *extra, *_COMMON_OPTIONS,
                            "-o", str(net_file)], cwd=work_dir)
