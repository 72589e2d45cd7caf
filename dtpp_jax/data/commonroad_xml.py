"""CommonRoad XML (2017a, 2018a, 2020a) -> plain records, with the standard library's
xml.etree.ElementTree.

commonroad-io reads 2020a files but pins protobuf==3.20.2, which cannot be installed beside
orbax-checkpoint (protobuf >= 6); and it does not read the 2017a / 2018a layouts of the NGSIM
scenarios. The subset read here is small (lanelets, traffic signs and lights, dynamic
obstacles), so one reader serves every layout:

- `<lanelet id>`: leftBound / rightBound points, predecessor / successor / adjacentLeft /
  adjacentRight refs (drivingDir), laneletType, userOneWay, speedLimit (2017a/2018a, m/s),
  trafficSignRef, trafficLightRef, stopLine points.
- `<trafficSign>` elements (trafficSignID, additionalValue); `<trafficLight>` cycle
  (cycleElement duration in time steps and color, optional timeOffset) and active flag.
- road users: 2017a/2018a `<obstacle>` with role dynamic, 2020a `<dynamicObstacle>`: type,
  shape (rectangle length/width, circle radius, polygon), initialState and trajectory states
  (position point, orientation, velocity, time: seconds in 2017a/2018a, step index in 2020a).
  Values are `<exact>` or an interval (its midpoint is used).
The planning problem (the removed ego's initial state and goal) is not read, nor are
obstacles given only as occupancy sets.

Errors (CommonRoadFormatError, a ValueError) name the file and the element: XML that is not
well formed (e.g. truncated), a reference to a lanelet / light / sign the file lacks, a
missing or non-finite coordinate.
"""
from __future__ import annotations

import dataclasses
import math
import xml.etree.ElementTree as ET

import numpy as np

from dtpp_jax.data.scenario_format import ScenarioFormatError

LANELET_LINKS = ("predecessor", "successor", "adjacentLeft", "adjacentRight")


class CommonRoadFormatError(ScenarioFormatError):
    """A CommonRoad file that cannot be read; the message names the file and the element."""


@dataclasses.dataclass(frozen=True)
class Lanelet:
    """One lanelet: boundaries (N, 2) m, links (lanelet ids), attributes as in the file."""

    id: int
    left: np.ndarray
    right: np.ndarray
    predecessors: list[int]
    successors: list[int]
    adjacent_left: tuple[int, bool] | None  # (id, same driving direction)
    adjacent_right: tuple[int, bool] | None
    types: list[str]
    users: list[str]
    speed_limit: float | None  # m/s (2017a/2018a <speedLimit>)
    sign_refs: list[int]
    light_refs: list[int]
    stop_line: np.ndarray | None  # (2, 2) m


@dataclasses.dataclass(frozen=True)
class Light:
    """A traffic light: cycle as (duration in steps, color) pairs, offset in steps."""

    id: int
    cycle: list[tuple[int, str]]
    offset: int
    active: bool
    position: np.ndarray | None  # (2,) m


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A road user: K states at file times (s in 2017a/2018a, steps in 2020a)."""

    id: int
    type: str
    length: float
    width: float
    time: np.ndarray  # (K,)
    xy: np.ndarray  # (K, 2) m
    heading: np.ndarray  # (K,) rad
    speed: np.ndarray  # (K,) m/s along the heading, nan where the file has none


@dataclasses.dataclass(frozen=True)
class Document:
    """The parsed file."""

    path: str
    version: str
    benchmark_id: str
    time_step: float  # s, the file's timeStepSize
    attributes: dict
    lanelets: dict[int, Lanelet]
    lights: dict[int, Light]
    signs: dict[int, list[tuple[str, list[str]]]]  # id -> [(trafficSignID, values)]
    obstacles: list[Obstacle]


def parse(path: str) -> Document:
    """Read one CommonRoad XML file (module docstring for what is read and the errors)."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as err:
        line, column = err.position
        raise CommonRoadFormatError(f"{path}: not well-formed XML at line {line}, column "
                                    f"{column} ({err}); truncated file?") from None
    except OSError as err:
        raise CommonRoadFormatError(f"{path}: cannot read ({err})") from None
    if root.tag != "commonRoad":
        raise CommonRoadFormatError(f"{path}: root element <{root.tag}>, expected <commonRoad>")
    attributes = dict(root.attrib)
    version = attributes.get("commonRoadVersion", "")
    time_step = _float(attributes.get("timeStepSize"), f"{path}: <commonRoad timeStepSize>")
    if not time_step > 0:
        raise CommonRoadFormatError(f"{path}: <commonRoad timeStepSize> is {time_step}, "
                                    f"expected > 0 s")
    lanelets = {}
    for element in root.findall("lanelet"):
        lanelet = _lanelet(element, path)
        lanelets[lanelet.id] = lanelet
    lights = {light.id: light for light in (_light(e, path) for e in root.findall("trafficLight"))}
    signs = {_int(e.get("id"), f"{path}: <trafficSign id>"): [
        (s.findtext("trafficSignID", "").strip(),
         [v.text.strip() for v in s.findall("additionalValue") if v.text])
        for s in e.findall("trafficSignElement")] for e in root.findall("trafficSign")}
    _check_references(lanelets, lights, signs, path)
    dynamic = [e for e in root.findall("obstacle") if e.findtext("role", "").strip() == "dynamic"]
    dynamic += root.findall("dynamicObstacle")
    # Obstacles given only as occupancy sets (no states) are not tracks.
    obstacles = [_obstacle(e, path) for e in dynamic
                 if e.find("initialState") is not None or e.find("trajectory/state") is not None]
    return Document(path=path, version=version, benchmark_id=attributes.get("benchmarkID", ""),
                    time_step=time_step, attributes=attributes, lanelets=lanelets,
                    lights=lights, signs=signs, obstacles=obstacles)


def _lanelet(element: ET.Element, path: str) -> Lanelet:
    lanelet_id = _int(element.get("id"), f"{path}: <lanelet id>")
    where = f"{path}: <lanelet id={lanelet_id}>"
    bounds = {}
    for tag in ("leftBound", "rightBound"):
        bound = element.find(tag)
        if bound is None:
            raise CommonRoadFormatError(f"{where}: missing <{tag}>")
        bounds[tag] = _points(bound, f"{where} <{tag}>")
        if len(bounds[tag]) < 2:
            raise CommonRoadFormatError(f"{where} <{tag}>: {len(bounds[tag])} point(s), "
                                        f"expected >= 2")
    stop = element.find("stopLine")
    stop_line = _points(stop, f"{where} <stopLine>") if stop is not None else None
    limit = element.findtext("speedLimit")
    return Lanelet(
        id=lanelet_id, left=bounds["leftBound"], right=bounds["rightBound"],
        predecessors=_refs(element, "predecessor", where),
        successors=_refs(element, "successor", where),
        adjacent_left=_adjacent(element.find("adjacentLeft"), where),
        adjacent_right=_adjacent(element.find("adjacentRight"), where),
        types=[e.text.strip() for e in element.findall("laneletType") if e.text],
        users=[e.text.strip() for e in element.findall("userOneWay") if e.text],
        speed_limit=None if limit is None else _float(limit, f"{where} <speedLimit>"),
        sign_refs=_refs(element, "trafficSignRef", where),
        light_refs=_refs(element, "trafficLightRef", where),
        stop_line=stop_line if stop_line is not None and len(stop_line) >= 2 else None)


def _light(element: ET.Element, path: str) -> Light:
    light_id = _int(element.get("id"), f"{path}: <trafficLight id>")
    where = f"{path}: <trafficLight id={light_id}>"
    cycle = element.find("cycle")
    if cycle is None:
        raise CommonRoadFormatError(f"{where}: missing <cycle>")
    elements = [(_int(c.findtext("duration"), f"{where} <cycleElement duration>"),
                 c.findtext("color", "").strip()) for c in cycle.findall("cycleElement")]
    if not elements or any(duration < 0 for duration, _ in elements) or \
            sum(d for d, _ in elements) <= 0:
        raise CommonRoadFormatError(f"{where}: <cycle> needs cycleElements with durations "
                                    f">= 0 steps and a positive total")
    offset = cycle.findtext("timeOffset")
    position = element.find("position/point")
    return Light(id=light_id, cycle=elements,
                 offset=0 if offset is None else _int(offset, f"{where} <timeOffset>"),
                 active=element.findtext("active", "true").strip().lower() != "false",
                 position=None if position is None else _point(position, f"{where} <position>"))


def _obstacle(element: ET.Element, path: str) -> Obstacle:
    obstacle_id = _int(element.get("id"), f"{path}: <{element.tag} id>")
    where = f"{path}: <{element.tag} id={obstacle_id}>"
    length, width = _shape(element.find("shape"), where)
    states = ([element.find("initialState")] if element.find("initialState") is not None
              else []) + element.findall("trajectory/state")
    if not states:
        raise CommonRoadFormatError(f"{where}: no states (initialState or trajectory)")
    time, xy, heading, speed = [], [], [], []
    for k, state in enumerate(states):
        at = f"{where} state {k}"
        point = state.find("position/point")
        if point is None:
            raise CommonRoadFormatError(f"{at}: missing <position><point>")
        xy.append(_point(point, f"{at} <position>"))
        time.append(_value(state.find("time"), f"{at} <time>"))
        heading.append(_value(state.find("orientation"), f"{at} <orientation>"))
        velocity = state.find("velocity")
        speed.append(math.nan if velocity is None else _value(velocity, f"{at} <velocity>"))
    order = np.argsort(time, kind="stable")
    times = np.asarray(time)[order]
    if np.any(np.diff(times) <= 0):
        raise CommonRoadFormatError(f"{where}: repeated state times")
    return Obstacle(id=obstacle_id, type=element.findtext("type", "unknown").strip(),
                    length=length, width=width, time=times, xy=np.asarray(xy)[order],
                    heading=np.asarray(heading)[order], speed=np.asarray(speed)[order])


def _shape(shape: ET.Element | None, where: str) -> tuple[float, float]:
    """(length, width) m of the first shape: rectangle, circle (diameter) or polygon extent."""
    if shape is None or len(shape) == 0:
        raise CommonRoadFormatError(f"{where}: missing <shape>")
    first = shape[0]
    if first.tag == "rectangle":
        return (_float(first.findtext("length"), f"{where} <rectangle length>"),
                _float(first.findtext("width"), f"{where} <rectangle width>"))
    if first.tag == "circle":
        diameter = 2.0 * _float(first.findtext("radius"), f"{where} <circle radius>")
        return diameter, diameter
    if first.tag == "polygon":
        extent = np.ptp(_points(first, f"{where} <polygon>"), axis=0)
        return float(extent.max()), float(extent.min())
    raise CommonRoadFormatError(f"{where}: <shape><{first.tag}> not supported (rectangle, "
                                f"circle, polygon)")


def _check_references(lanelets: dict, lights: dict, signs: dict, path: str) -> None:
    for lanelet in lanelets.values():
        where = f"{path}: <lanelet id={lanelet.id}>"
        links = [("predecessor", r) for r in lanelet.predecessors] + \
            [("successor", r) for r in lanelet.successors] + \
            [(tag, adj[0]) for tag, adj in (("adjacentLeft", lanelet.adjacent_left),
                                            ("adjacentRight", lanelet.adjacent_right)) if adj]
        for tag, ref in links:
            if ref not in lanelets:
                raise CommonRoadFormatError(f"{where} <{tag} ref={ref}>: no lanelet {ref} in "
                                            f"the file")
        for ref in lanelet.light_refs:
            if ref not in lights:
                raise CommonRoadFormatError(f"{where} <trafficLightRef ref={ref}>: no "
                                            f"trafficLight {ref} in the file")
        for ref in lanelet.sign_refs:
            if ref not in signs:
                raise CommonRoadFormatError(f"{where} <trafficSignRef ref={ref}>: no "
                                            f"trafficSign {ref} in the file")


def _refs(element: ET.Element, tag: str, where: str) -> list[int]:
    return [_int(e.get("ref"), f"{where} <{tag} ref>") for e in element.findall(tag)]


def _adjacent(element: ET.Element | None, where: str) -> tuple[int, bool] | None:
    if element is None:
        return None
    ref = _int(element.get("ref"), f"{where} <{element.tag} ref>")
    return ref, element.get("drivingDir", "same") == "same"


def _points(element: ET.Element, where: str) -> np.ndarray:
    """(N, 2) float64 from the <point> children of element."""
    points = [_point(p, f"{where} point {k}") for k, p in enumerate(element.findall("point"))]
    return np.asarray(points, np.float64).reshape(-1, 2)


def _point(point: ET.Element, where: str) -> np.ndarray:
    return np.array([_float(point.findtext("x"), f"{where} <x>"),
                     _float(point.findtext("y"), f"{where} <y>")])


def _value(element: ET.Element | None, where: str) -> float:
    """An <exact> value, or the midpoint of <intervalStart>/<intervalEnd>."""
    if element is None:
        raise CommonRoadFormatError(f"{where}: missing")
    exact = element.findtext("exact")
    if exact is not None:
        return _float(exact, f"{where} <exact>")
    start, end = element.findtext("intervalStart"), element.findtext("intervalEnd")
    if start is None or end is None:
        raise CommonRoadFormatError(f"{where}: neither <exact> nor an interval")
    return 0.5 * (_float(start, f"{where} <intervalStart>") +
                  _float(end, f"{where} <intervalEnd>"))


def _float(text: str | None, where: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise CommonRoadFormatError(f"{where}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise CommonRoadFormatError(f"{where}: {text!r} is not a finite number")
    return value


def _int(text: str | None, where: str) -> int:
    try:
        return int(str(text).strip())
    except ValueError:
        raise CommonRoadFormatError(f"{where}: {text!r} is not an integer") from None
