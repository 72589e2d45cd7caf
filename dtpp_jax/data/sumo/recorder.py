"""Running one SUMO simulation through libsumo (traci as a fallback) and recording it at 10 Hz.

The simulation uses the sub-lane model (continuous lateral motion during lane changes), no
teleports, and SUMO's own `--seed`; after a warm-up the state of every vehicle, person and
traffic light is read at every 0.1 s step, together with every collision SUMO detects
(on roads and inside junctions, vehicles and pedestrians alike) and every teleport. Values
are SUMO's raw conventions (front-bumper positions, angles in degrees clockwise from north);
scenario.py converts them.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from dtpp_jax.data.sumo.binaries import SumoUnavailableError, binary, tool_environment

STEP_S = 0.1


@dataclasses.dataclass
class ObjectLog:
    """One vehicle or person: per-step SUMO values (lists, one entry per recorded step).

    steps: recorded step indices where it exists; front_xyz (m, front bumper for vehicles),
    angle_deg (clockwise from north), speed (m/s, along the heading), lateral_speed (m/s,
    positive to the left), lane_id (str, '' for persons); dimensions in m; vclass, vtype.
    """

    kind: str  # 'vehicle' or 'person'
    vclass: str
    vtype: str
    length: float
    width: float
    height: float
    steps: list = dataclasses.field(default_factory=list)
    front_xyz: list = dataclasses.field(default_factory=list)
    angle_deg: list = dataclasses.field(default_factory=list)
    speed: list = dataclasses.field(default_factory=list)
    lateral_speed: list = dataclasses.field(default_factory=list)
    lane_id: list = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Recording:
    """A recorded run: T steps, objects by SUMO id (first-seen order), traffic-light logs.

    signal_links: tls id -> list over link index of (incoming lane, outgoing lane, via lane).
    signal_states: tls id -> list of T state strings (one char per link, SUMO's 'rRgGyYuoOs').
    collisions: (step, collider id, victim id, SUMO collision type) per detected collision.
    teleports: number of vehicles SUMO teleported while recording (0 with teleports off).
    """

    num_steps: int
    objects: dict
    signal_links: dict
    signal_states: dict
    collisions: list = dataclasses.field(default_factory=list)
    teleports: int = 0


def _backend():
    """libsumo if importable, else traci (same API, slower: a socket per call)."""
    try:
        import libsumo

        return libsumo
    except ImportError:
        try:
            import traci

            return traci
        except ImportError as err:
            raise SumoUnavailableError("neither libsumo nor traci is installed "
                                       "(pip install -e .[sumo])") from err


def sumo_command(net_file: Path, route_file: Path, *, seed: int, end_s: float,
                 lateral_resolution: float) -> list[str]:
    """The sumo command line: 0.1 s steps, sub-lane model, no teleports, seeded, quiet."""
    return [binary("sumo"), "-n", str(net_file), "-r", str(route_file),
            "--step-length", f"{STEP_S}", "--lateral-resolution", f"{lateral_resolution}",
            "--seed", str(int(seed)), "--begin", "0", "--end", f"{end_s:.1f}",
            "--time-to-teleport", "-1", "--collision.action", "warn",
            "--intermodal-collision.action", "warn",
            "--collision.check-junctions", "true", "--max-depart-delay", "20",
            "--ignore-route-errors", "true",
            "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
            "--xml-validation", "never", "--threads", "1"]


def record(net_file: Path, route_file: Path, *, seed: int, warmup_s: float, num_steps: int,
           lateral_resolution: float = 0.64) -> Recording:
    """Simulate `warmup_s` seconds, then record `num_steps` steps of 0.1 s.

    Returns a Recording of raw SUMO values. Raises SumoUnavailableError without SUMO.
    """
    sumo = _backend()
    import os

    os.environ.setdefault("SUMO_HOME", tool_environment()["SUMO_HOME"])
    warmup_steps = int(round(warmup_s / STEP_S))
    end_s = (warmup_steps + num_steps + 5) * STEP_S
    sumo.start(sumo_command(net_file, route_file, seed=seed, end_s=end_s,
                            lateral_resolution=lateral_resolution))
    try:
        for _ in range(warmup_steps):
            sumo.simulationStep()
        signal_ids = sorted(sumo.trafficlight.getIDList())
        links = {tls: [tuple(group[0]) if group else ("", "", "")
                       for group in sumo.trafficlight.getControlledLinks(tls)]
                 for tls in signal_ids}
        states = {tls: [] for tls in signal_ids}
        objects: dict = {}
        collisions, teleports = [], 0
        for step in range(num_steps):
            sumo.simulationStep()
            _log_vehicles(sumo, objects, step)
            _log_persons(sumo, objects, step)
            for tls in signal_ids:
                states[tls].append(sumo.trafficlight.getRedYellowGreenState(tls))
            collisions += [(step, c.collider, c.victim, c.type)
                           for c in sumo.simulation.getCollisions()]
            teleports += sumo.simulation.getStartingTeleportNumber()
    finally:
        sumo.close()
    return Recording(num_steps=num_steps, objects=objects, signal_links=links,
                     signal_states=states, collisions=collisions, teleports=teleports)


def _log_vehicles(sumo, objects: dict, step: int) -> None:
    api = sumo.vehicle
    for vid in api.getIDList():
        log = objects.get(vid)
        if log is None:
            log = objects[vid] = ObjectLog(kind="vehicle", vclass=api.getVehicleClass(vid),
                                           vtype=api.getTypeID(vid), length=api.getLength(vid),
                                           width=api.getWidth(vid), height=api.getHeight(vid))
        log.steps.append(step)
        log.front_xyz.append(api.getPosition3D(vid))
        log.angle_deg.append(api.getAngle(vid))
        log.speed.append(api.getSpeed(vid))
        log.lateral_speed.append(api.getLateralSpeed(vid))
        log.lane_id.append(api.getLaneID(vid))


def _log_persons(sumo, objects: dict, step: int) -> None:
    api = sumo.person
    for pid in api.getIDList():
        log = objects.get(pid)
        if log is None:
            log = objects[pid] = ObjectLog(kind="person", vclass="pedestrian",
                                           vtype=api.getTypeID(pid), length=api.getLength(pid),
                                           width=api.getWidth(pid), height=api.getHeight(pid))
        log.steps.append(step)
        log.front_xyz.append(api.getPosition3D(pid))
        log.angle_deg.append(api.getAngle(pid))
        log.speed.append(api.getSpeed(pid))
        log.lateral_speed.append(0.0)
        log.lane_id.append("")
