"""Traffic demand: randomised vehicle types / driver parameters, routed vehicles, pedestrians.

Everything is drawn from the caller's numpy Generator and written as one SUMO route file, so
a seed fixes the demand exactly. Routes are shortest paths computed with sumolib between
fringe edges (where the network begins and ends), so every vehicle can reach its destination.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

# Arrivals per second (vehicles, pedestrians), drawn uniformly per scenario, by network kind.
VEHICLE_RATE = {"grid_tls": (0.45, 0.8), "spider_unsig": (0.3, 0.55), "arterial": (0.6, 1.0),
                "merge": (0.7, 1.1), "roundabout": (0.3, 0.55)}
PEDESTRIAN_RATE = (0.1, 0.3)
MAX_SPEED_FACTOR = 1.0  # desired speed / posted limit: nobody plans to speed
MIN_TIME_GAP_S = 1.2  # smallest desired time gap (IDM tau) of any driver population


@dataclasses.dataclass(frozen=True)
class Demand:
    """A route file on disk and what it holds (counts, vehicle type parameters)."""

    route_file: Path
    num_vehicles: int
    num_persons: int
    vehicle_types: list[dict]


def vehicle_types(rng: np.random.Generator, *, allow_bicycles: bool, count: int = 6) -> list[dict]:
    """`count` randomised SUMO vType attribute dicts (id, vClass, sizes m, driver parameters).

    Passenger cars dominate; trucks and (on urban networks) bicycles appear with lower weight.
    Each dict also holds 'weight' (share of the demand), which is not a SUMO attribute.
    """
    classes = ["passenger", "passenger", "passenger", "truck"] + (["bicycle"] if allow_bicycles
                                                                  else ["passenger"])
    types = []
    for index in range(count):
        vclass = classes[index % len(classes)] if index < len(classes) else str(
            rng.choice(classes))
        types.append({"id": f"t{index}_{vclass}", "vClass": vclass,
                      "weight": round(float(rng.uniform(0.5, 1.5)) *
                                      (0.25 if vclass != "passenger" else 1.0), 3),
                      **_body(rng, vclass), **_driver(rng, vclass)})
    return types


def _body(rng: np.random.Generator, vclass: str) -> dict:
    """Box size (m), comfortable acceleration / deceleration (m/s^2) and top speed (m/s).

    For IDM, `accel` and `decel` are the comfortable values a and b; SUMO only brakes harder
    (up to `emergencyDecel`) when a leader brakes unexpectedly.
    """
    if vclass == "truck":
        size = (rng.uniform(7.0, 12.0), rng.uniform(2.35, 2.55), rng.uniform(3.0, 3.8))
        limits = {"accel": rng.uniform(0.7, 1.1), "decel": rng.uniform(1.5, 2.2),
                  "maxSpeed": rng.uniform(22.0, 27.0)}
    elif vclass == "bicycle":
        size = (rng.uniform(1.6, 1.9), rng.uniform(0.6, 0.75), rng.uniform(1.6, 1.8))
        limits = {"accel": rng.uniform(0.6, 1.0), "decel": rng.uniform(1.5, 2.2),
                  "maxSpeed": rng.uniform(4.5, 7.0)}
    else:
        size = (rng.uniform(4.1, 5.1), rng.uniform(1.7, 1.95), rng.uniform(1.4, 1.75))
        limits = {"accel": rng.uniform(1.0, 1.8), "decel": rng.uniform(1.8, 2.6),
                  "maxSpeed": rng.uniform(40.0, 55.0)}
    body = {"length": size[0], "width": size[1], "height": size[2], **limits}
    return {k: round(float(v), 3) for k, v in body.items()}


def _driver(rng: np.random.Generator, vclass: str) -> dict:
    """Car-following, junction and (sub-lane) lane-changing parameters of one careful driver
    population.

    IDM (smooth acceleration, no random dawdling) with a desired speed of at most the posted
    limit (speedFactor <= MAX_SPEED_FACTOR), a desired time gap `tau` >= MIN_TIME_GAP_S and a
    standstill gap `minGap` >= 2.5 m; lane changes only into gaps the follower accepts
    (lcAssertive <= 1), no impatience at junctions, slow lateral motion.
    """
    speed_mean = rng.uniform(0.78, 0.95) if vclass != "bicycle" else 0.9
    driver = {
        "carFollowModel": "IDM",
        "speedFactor": f"normc({speed_mean:.3f},0.050,0.650,{MAX_SPEED_FACTOR:.3f})",
        "sigma": 0.0,
        "tau": round(float(rng.uniform(MIN_TIME_GAP_S + 0.1, 1.9)), 3),
        "delta": round(float(rng.uniform(3.5, 4.5)), 3),
        "minGap": round(float(rng.uniform(2.5, 3.5)), 3),
        "emergencyDecel": 7.5,
        "impatience": 0.0,
        "jmIgnoreFoeProb": 0.0,
        "jmTimegapMinor": round(float(rng.uniform(2.0, 3.0)), 3),
        "lcAssertive": round(float(rng.uniform(0.7, 1.0)), 3),
        "lcSpeedGain": round(float(rng.uniform(0.8, 2.0)), 3),
        "lcCooperative": round(float(rng.uniform(0.6, 1.0)), 3),
        "lcStrategic": round(float(rng.uniform(0.8, 2.0)), 3),
        "lcKeepRight": round(float(rng.uniform(0.5, 1.5)), 3),
        "lcImpatience": 0.0,
        "lcSigma": 0.0,
        "lcAccelLat": round(float(rng.uniform(0.4, 0.7)), 3),
        "maxSpeedLat": round(float(rng.uniform(0.6, 1.0)), 3),
        "minGapLat": round(float(rng.uniform(0.7, 1.0)), 3),
        "latAlignment": "right" if vclass == "bicycle" else "center",
    }
    return driver


def build_demand(net, kind: str, rng: np.random.Generator, route_file: Path, *,
                 end_time_s: float, with_pedestrians: bool) -> Demand:
    """Write vehicles (and persons) departing in [0, end_time_s) s to `route_file`.

    Args:
      net: a sumolib.net.Net of the network.
      kind: the network kind (selects the arrival rate).
      rng: numpy Generator; the only source of randomness.
      end_time_s: last departure time (s); arrivals are a Poisson process.
      with_pedestrians: add persons walking between random sidewalk edges.
    """
    types = vehicle_types(rng, allow_bicycles=with_pedestrians)
    sources, sinks = _fringe_edges(net)
    if not sources or not sinks:
        raise ValueError(f"network {kind!r} has no fringe edges to start/end routes")
    weights = np.array([t["weight"] for t in types])
    items = []  # (depart s, sort key, xml)
    for index, depart in enumerate(_poisson_times(rng, rng.uniform(*VEHICLE_RATE[kind]),
                                                  end_time_s)):
        vtype = types[int(rng.choice(len(types), p=weights / weights.sum()))]
        route = _random_route(net, rng, sources, sinks, vtype["vClass"])
        if route is None:
            continue
        items.append((depart, f"v{index:04d}", f'    <vehicle id="v{index:04d}" type="{vtype["id"]}" '
                      f'depart="{depart:.1f}" departLane="best" departSpeed="max">\n'
                      f'        <route edges="{" ".join(route)}"/>\n    </vehicle>'))
    num_vehicles = len(items)
    if with_pedestrians:
        walkable = sorted(e.getID() for e in net.getEdges(withInternal=False)
                          if e.allows("pedestrian"))
        for index, depart in enumerate(_poisson_times(rng, rng.uniform(*PEDESTRIAN_RATE),
                                                      end_time_s)):
            start, end = rng.choice(len(walkable), size=2, replace=False)
            items.append((depart, f"p{index:04d}", f'    <person id="p{index:04d}" '
                          f'depart="{depart:.1f}" departPos="random" type="ped">\n'
                          f'        <walk from="{walkable[start]}" to="{walkable[end]}" '
                          f'arrivalPos="random"/>\n    </person>'))
    items.sort(key=lambda item: (round(item[0], 1), item[1]))
    lines = ["<routes>"] + [_vtype_xml(t) for t in types]
    lines.append('    <vType id="ped" vClass="pedestrian" length="0.25" width="0.5" '
                 'height="1.7" speedFactor="normc(1.0,0.15,0.6,1.5)"/>')
    lines += [xml for _, _, xml in items] + ["</routes>"]
    route_file.write_text("\n".join(lines) + "\n")
    return Demand(route_file=route_file, num_vehicles=num_vehicles,
                  num_persons=len(items) - num_vehicles, vehicle_types=types)


def _vtype_xml(vtype: dict) -> str:
    attributes = " ".join(f'{k}="{v}"' for k, v in vtype.items() if k != "weight")
    return f"    <vType {attributes}/>"


def _poisson_times(rng: np.random.Generator, rate: float, end_time_s: float) -> list[float]:
    """Departure times (s, rounded to the 0.1 s step) of a Poisson process of `rate` per s."""
    count = int(rng.poisson(rate * end_time_s))
    return sorted(float(np.round(t, 1)) for t in rng.uniform(0.0, end_time_s, size=count))


def _vehicle_edges(net) -> list:
    return [e for e in net.getEdges(withInternal=False)
            if any(l.allows("passenger") for l in e.getLanes())]


def _fringe_edges(net) -> tuple[list, list]:
    """Edges that enter the network from a dead end (sources) and that leave it (sinks)."""
    edges = _vehicle_edges(net)
    ids = {e.getID() for e in edges}

    def is_fringe(node) -> bool:  # a dead end, or a node traffic only enters or only leaves
        incoming = [e for e in node.getIncoming() if e.getID() in ids]
        outgoing = [e for e in node.getOutgoing() if e.getID() in ids]
        return node.getType() == "dead_end" or not incoming or not outgoing

    sources = [e for e in edges if is_fringe(e.getFromNode())]
    sinks = [e for e in edges if is_fringe(e.getToNode())]
    return sorted(sources, key=lambda e: e.getID()), sorted(sinks, key=lambda e: e.getID())


def _random_route(net, rng: np.random.Generator, sources: list, sinks: list,
                  vclass: str) -> list[str] | None:
    """Edge ids of the shortest path between a random source and sink (None if none found)."""
    for _ in range(8):
        start = sources[int(rng.integers(len(sources)))]
        end = sinks[int(rng.integers(len(sinks)))]
        if end.getToNode() == start.getFromNode():
            continue  # straight back where it came from
        path, _ = net.getShortestPath(start, end, vClass=vclass)
        if path:
            return [e.getID() for e in path]
    return None
