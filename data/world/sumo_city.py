"""One city's traffic: seeded demand, parking bays, a bounded SUMO run, parsed tracks.

Everything here is deterministic for a given (city, preset, seed): netgenerate and SUMO are seeded,
demand is drawn from ``random.Random(seed)``, and nothing depends on wall-clock time or hash order.
"""

from __future__ import annotations

import csv
import math
import random
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .network import CityNetwork, run_tool, sumo_binary, vehicle_connectivity, vehicle_edges
from .presets import WorldPreset

STEP_S = 0.5  # SUMO step = nuScenes key-frame interval

# vType id -> (nuScenes category, vClass, length, width, height, speedFactor distribution, extra attributes)
VTYPES: dict[str, tuple[str, str, float, float, float, str, str]] = {
    "car": (
        "vehicle.car",
        "passenger",
        4.6,
        1.9,
        1.6,
        "normc(1.0,0.18,0.55,1.6)",
        'sigma="0.6"',
    ),
    "car2": (
        "vehicle.car",
        "passenger",
        4.2,
        1.8,
        1.5,
        "normc(1.05,0.2,0.55,1.7)",
        'sigma="0.4" accel="3.0" decel="5.0"',
    ),
    "truck": ("vehicle.truck", "truck", 8.5, 2.5, 3.4, "normc(0.9,0.1,0.6,1.2)", 'accel="1.2"'),
    "bus": ("vehicle.bus.rigid", "bus", 11.5, 2.55, 3.2, "normc(0.85,0.1,0.6,1.1)", 'accel="1.0"'),
    "bike": ("vehicle.bicycle", "bicycle", 1.8, 0.65, 1.7, "normc(1.0,0.2,0.5,1.5)", ""),
    "ped": ("human.pedestrian.adult", "pedestrian", 0.5, 0.6, 1.75, "normc(1.0,0.2,0.5,1.5)", ""),
}
VEHICLE_MIX: tuple[tuple[str, float], ...] = (
    ("car", 0.52),
    ("car2", 0.27),
    ("truck", 0.07),
    ("bus", 0.04),
    ("bike", 0.10),
)


def longest_vehicles() -> dict[str, float]:
    """SUMO vClass -> length of its longest vType in ``VTYPES`` (vehicles only, no pedestrians)."""
    out: dict[str, float] = {}
    for _cat, vclass, length, *_rest in VTYPES.values():
        if vclass != "pedestrian":
            out[vclass] = max(out.get(vclass, 0.0), length)
    return out


# A lane change takes this long (SUMO's default 0 is instantaneous: a 3 m sideways jump in one step).
LANE_CHANGE_ARGS: tuple[str, ...] = ("--lanechange.duration", "3")
DEPART_ATTRS = 'departLane="best" departSpeed="random" departPos="random"'
PARKING_FRACTION = 0.06  # vehicles that park on their destination edge for a while

@dataclass
class ParkingBay:
    """A road-side parking bay cut into the sidewalk next to a curb lane, with parallel parking spaces."""

    area_id: str
    lane: str
    edge: str
    start: float
    end: float
    polygon: Any  # shapely Polygon, global metres
    spaces: list[tuple[float, float, float]]  # (front x, front y, navigational angle) of a parked car


def plan_parking(
    net: Any, trip_edges: list[Any], lefthand: bool, rng: random.Random, fraction: float = 0.35
) -> list[ParkingBay]:
    """Bays along ``fraction`` of the long roads: 2.2 m wide, outside the curb lane, spaces every 6.5 m."""
    from shapely.geometry import LineString
    from shapely.ops import substring

    bays = []
    for edge in trip_edges:
        lanes = [ln for ln in edge.getLanes() if ln.allows("passenger")]
        if not lanes or rng.random() > fraction:
            continue
        curb = lanes[0]  # lane indices count from the curb outwards (sidewalk first), both drive sides
        length = curb.getLength()
        if length < 45.0:
            continue
        line = LineString(curb.getShape())
        scale = line.length / length  # SUMO lane positions are in lane length units
        s0, s1 = 12.0, length - 12.0
        centre = substring(line, s0 * scale, s1 * scale)
        side = 1.0 if lefthand else -1.0  # shapely: positive offsets go left
        half = curb.getWidth() / 2.0
        bay_line = centre.offset_curve(side * (half + 1.1), join_style="mitre")
        if bay_line.is_empty or bay_line.geom_type != "LineString" or bay_line.length < 8.0:
            continue
        polygon = bay_line.buffer(1.15, cap_style="flat", join_style="mitre")
        spaces = []
        d = 1.0
        while d + 5.6 <= bay_line.length:
            front = bay_line.interpolate(d + 4.6)
            back = bay_line.interpolate(d)
            heading = math.atan2(front.y - back.y, front.x - back.x)
            spaces.append((front.x, front.y, (90.0 - math.degrees(heading)) % 360.0))
            d += 6.5
        if spaces:
            bays.append(ParkingBay(f"pa{len(bays)}", curb.getID(), edge.getID(), s0, s1, polygon, spaces))
    return bays


def write_parking(bays: list[ParkingBay], out: Path) -> None:
    """SUMO additional file: one parkingArea per bay, explicit spaces (angle in SUMO's lot convention)."""
    lines = ["<additional>"]
    for b in bays:
        lines.append(
            f'  <parkingArea id="{b.area_id}" lane="{b.lane}" startPos="{b.start:.2f}" '
            f'endPos="{b.end:.2f}" roadsideCapacity="0">'
        )
        for x, y, nav in b.spaces:
            # a lot's angle a is reported in FCD as the navigational angle (180 - a)
            lines.append(
                f'    <space x="{x:.2f}" y="{y:.2f}" width="2.2" length="6.0" '
                f'angle="{(180.0 - nav) % 360.0:.2f}"/>'
            )
        lines.append("  </parkingArea>")
    lines.append("</additional>")
    out.write_text("\n".join(lines) + "\n")


MIN_TRIP_M, MAX_TRIP_M = 150.0, 650.0  # straight-line trip length: bounded, so density scales with area


def _midpoint(edge: Any) -> tuple[float, float]:
    shape = edge.getLanes()[0].getShape()
    return shape[len(shape) // 2]


def _destination(
    origin: Any, edges: list[Any], centres: dict[str, tuple[float, float]], rng: random.Random
) -> Any:
    """A destination 150-650 m (straight line) from ``origin`` when one is found in 30 draws."""
    ox, oy = centres[origin.getID()]
    z = origin
    for _ in range(30):
        z = rng.choice(edges)
        if z is not origin and MIN_TRIP_M <= math.dist((ox, oy), centres[z.getID()]) <= MAX_TRIP_M:
            return z
    return z if z is not origin else edges[(edges.index(origin) + 1) % len(edges)]


def _vehicle_trips(
    net: Any, trip_edges: list[Any], bays: list[ParkingBay], period: float, preset: WorldPreset,
    sim_end: float, rng: random.Random,
) -> tuple[list[tuple[float, int, str]], set[str]]:
    """(depart, 0, ``<trip>``) of every vehicle, an early burst filling the city before the warm-up ends
    then a steady stream; returns them and the SUMO ids of the vehicles that park."""
    centres = {e.getID(): _midpoint(e) for e in trip_edges}
    kinds = [k for k, _ in VEHICLE_MIX]
    weights = [w for _, w in VEHICLE_MIX]
    events: list[tuple[float, int, str]] = []
    parking: set[str] = set()
    t, i = 0.0, 0
    while t < sim_end - 30.0:
        kind = rng.choices(kinds, weights)[0]
        a = rng.choice(trip_edges)
        z = _destination(a, trip_edges, centres, rng)
        stop, arrival = "", ""
        if kind in ("car", "car2") and bays and rng.random() < PARKING_FRACTION:
            bay = rng.choice(bays)
            z = net.getEdge(bay.edge)
            if z.getID() == a.getID():
                a = rng.choice([e for e in trip_edges if e.getID() != z.getID()])
            stop = f'<stop parkingArea="{bay.area_id}" duration="{rng.uniform(60.0, 600.0):.0f}"/>'
            arrival = ' arrivalPos="max"'
            parking.add(f"v{i}")
        body = (
            f'<trip id="v{i}" type="{kind}" depart="{t:.1f}" from="{a.getID()}" to="{z.getID()}" '
            f"{DEPART_ATTRS}{arrival}"
        )
        events.append((t, 0, body + (f">{stop}</trip>" if stop else "/>")))
        i += 1
        t += rng.expovariate(1.0 / period) * (0.5 if t < preset.warmup_s * 0.5 else 1.0)
    return events, parking


def _person_trips(ped_edges: list[Any], period: float, sim_end: float,
                  rng: random.Random) -> list[tuple[float, int, str]]:
    """(depart, 1, ``<person>``) of every pedestrian (none with fewer than two walkable edges)."""
    if len(ped_edges) < 2:
        return []
    centres = {e.getID(): _midpoint(e) for e in ped_edges}
    events = []
    t, i = 0.0, 0
    while t < sim_end - 30.0:
        a = rng.choice(ped_edges)
        z = _destination(a, ped_edges, centres, rng)
        events.append((t, 1, f'<person id="p{i}" type="ped" depart="{t:.1f}" departPos="random">'
                             f'<personTrip from="{a.getID()}" to="{z.getID()}"/></person>'))
        i += 1
        t += rng.expovariate(1.0 / period)
    return events


def write_demand(
    city: CityNetwork, preset: WorldPreset, seed: int, sim_end: float, out: Path, parking_out: Path
) -> tuple[set[str], list[ParkingBay]]:
    """Seeded trips (cars, trucks, buses, bicycles, some ending in a road-side parking bay) and pedestrian
    trips, sorted by departure; the parking bays go to ``parking_out`` (a SUMO additional file).

    :return: (SUMO ids of the vehicles that park, the parking bays).
    """
    import sumolib

    net = sumolib.net.readNet(str(city.net_file))
    rng = random.Random(f"{seed}/{city.spec.location}/demand")
    core = vehicle_connectivity(net).core
    trip_edges = [e for e in vehicle_edges(net) if e.getID() in core]
    ped_edges = sorted(
        (e for e in net.getEdges() if e.getFunction() == ""
         and any(lane.allows("pedestrian") and not lane.allows("passenger") for lane in e.getLanes())),
        key=lambda e: e.getID(),
    )
    bays = plan_parking(
        net, trip_edges, city.spec.lefthand, random.Random(f"{seed}/{city.spec.location}/bays")
    )
    write_parking(bays, parking_out)
    # Demand scales with the road length (not the area), so every city kind gets similar densities.
    lane_km = sum(ln.getLength() for e in trip_edges for ln in e.getLanes() if ln.allows("passenger")) / 1e3
    walk_km = sum(e.getLength() for e in ped_edges) / 1e3
    veh_period = 1.0 / (preset.vehicles_per_s_per_lane_km * max(lane_km, 0.5))
    ped_period = 1.0 / (preset.pedestrians_per_s_per_km * max(walk_km, 0.5))
    lines = ["<routes>"]
    for vid, (_cat, vclass, length, width, height, speed_factor, extra) in VTYPES.items():
        lines.append(
            f'  <vType id="{vid}" vClass="{vclass}" length="{length}" width="{width}" '
            f'height="{height}" speedFactor="{speed_factor}" {extra}/>'
        )
    events, parking = _vehicle_trips(net, trip_edges, bays, veh_period, preset, sim_end, rng)
    events += _person_trips(ped_edges, ped_period, sim_end, rng)
    events.sort(key=lambda e: (e[0], e[1]))
    lines += ["  " + e[2] for e in events]
    lines.append("</routes>")
    out.write_text("\n".join(lines) + "\n")
    return parking, bays


@dataclass
class Tracks:
    """All agents' states of one city run, one row per (agent, step), sorted by step then agent.

    Arrays: ``step`` [N] int32, ``agent`` [N] int32 (index into ``agent_ids``/``agent_types``),
    ``x``/``y`` [N] float64 box centre (global metres), ``yaw`` [N] float64 (radians, ccw from east),
    ``speed`` [N] float32 (m/s), ``lane`` [N] int32 (index into ``lanes``, -1 for none).
    """

    agent_ids: list[str]
    agent_types: list[str]
    lanes: list[str]
    step: np.ndarray
    agent: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    lane: np.ndarray

    def step_slices(self) -> np.ndarray:
        """``bounds[s]:bounds[s+1]`` are the rows of step ``s``; shape [max_step + 2]."""
        n_steps = int(self.step.max()) + 1 if len(self.step) else 0
        return np.searchsorted(self.step, np.arange(n_steps + 1), side="left")


def _sumo_command(city: CityNetwork, routes: Path, parking: Path, seed: int, sim_end: float,
                  fcd: Path) -> list[str]:
    """The ``sumo`` command line of one city run, writing its floating-car data to ``fcd`` (CSV)."""
    return [
        sumo_binary("sumo"), "-n", str(city.net_file), "-r", str(routes), "-a", str(parking),
        "--step-length", str(STEP_S), "--begin", "0", "--end", f"{sim_end:.1f}",
        "--seed", str(seed % (2**31)),
        "--no-step-log", "--no-warnings", "--ignore-route-errors", "--time-to-teleport", "90",
        "--max-depart-delay", "20", "--pedestrian.model", "striping", "--threads", "1", *LANE_CHANGE_ARGS,
        "--fcd-output", str(fcd), "--fcd-output.attributes", "x,y,angle,speed,lane,type",
    ]


@dataclass
class _FcdRows:
    """SUMO's floating-car rows, gathered into typed arrays (8 bytes a value instead of ~32 for lists: a
    full-preset city has ~10 M rows), each track split into agents at its gaps and jumps."""

    agent_ids: list[str] = field(default_factory=list)
    agent_types: list[str] = field(default_factory=list)
    lanes: list[str] = field(default_factory=list)
    agent_index: dict[str, int] = field(default_factory=dict)
    lane_index: dict[str, int] = field(default_factory=dict)
    last: dict[str, tuple[int, float, float, float]] = field(default_factory=dict)  # sid -> (step, x, y, v)
    segment: dict[str, int] = field(default_factory=dict)
    step: array = field(default_factory=lambda: array("i"))
    agent: array = field(default_factory=lambda: array("i"))
    lane: array = field(default_factory=lambda: array("i"))
    x: array = field(default_factory=lambda: array("d"))
    y: array = field(default_factory=lambda: array("d"))
    angle: array = field(default_factory=lambda: array("d"))
    speed: array = field(default_factory=lambda: array("f"))

    def _agent(self, sid: str, step: int, fx: float, fy: float, speed: float, vtype: str) -> int:
        prev = self.last.get(sid)
        # A gap (teleport off the network) or a jump no speed explains (a teleport to the next free
        # lane after a jam) ends the track: what follows is a new agent.
        if prev is not None and (
            step != prev[0] + 1 or math.hypot(fx - prev[1], fy - prev[2]) > STEP_S * max(prev[3], speed) + 4.0
        ):
            self.segment[sid] = self.segment.get(sid, 0) + 1
        self.last[sid] = (step, fx, fy, speed)
        key = f"{sid}#{self.segment.get(sid, 0)}"
        if key not in self.agent_index:
            self.agent_index[key] = len(self.agent_ids)
            self.agent_ids.append(key)
            self.agent_types.append(vtype)
        return self.agent_index[key]

    def add(self, sid: str, step: int, fx: float, fy: float, angle: float, speed: float, vtype: str,
            lane_name: str) -> None:
        ai = self._agent(sid, step, fx, fy, speed, vtype)
        li = -1
        if lane_name:
            if lane_name not in self.lane_index:
                self.lane_index[lane_name] = len(self.lanes)
                self.lanes.append(lane_name)
            li = self.lane_index[lane_name]
        self.step.append(step)
        self.agent.append(ai)
        self.x.append(fx)
        self.y.append(fy)
        self.angle.append(angle)
        self.speed.append(speed)
        self.lane.append(li)


def _read_fcd(fcd: Path) -> _FcdRows:
    """Every vehicle row of SUMO's CSV floating-car output, in file order."""
    rows = _FcdRows()
    with fcd.open(newline="") as fh:
        reader = csv.reader(fh, delimiter=";")
        col = {name: i for i, name in enumerate(next(reader))}
        ci, cx, cy = col["vehicle_id"], col["vehicle_x"], col["vehicle_y"]
        ca, ct, cv, cl = col["vehicle_angle"], col["vehicle_type"], col["vehicle_speed"], col["vehicle_lane"]
        ctime = col["timestep_time"]
        for r in reader:
            if len(r) <= cl or not r[ci]:
                continue
            step = int(round(float(r[ctime]) / STEP_S))
            rows.add(r[ci], step, float(r[cx]), float(r[cy]), float(r[ca]), float(r[cv]), r[ct], r[cl])
    return rows


def run_sumo(
    city: CityNetwork, routes: Path, parking: Path, seed: int, sim_end: float, workdir: Path
) -> Tracks:
    """Simulate ``sim_end`` seconds at 0.5 s steps and return box-centre tracks.

    SUMO reports the front bumper; the centre is shifted back half the vType length along the heading.
    A track that disappears and reappears, or jumps further than its speed explains (a teleport after
    a jam), is split into separate agents.
    """
    fcd = workdir / "fcd.csv"
    command = _sumo_command(city, routes, parking, seed, sim_end, fcd)
    run_tool(command, workdir, f"sumo for {city.spec.location}")
    rows = _read_fcd(fcd)
    lengths = {k: v[2] for k, v in VTYPES.items()}
    step = np.frombuffer(rows.step, np.int32)
    agent = np.frombuffer(rows.agent, np.int32)
    angle = np.radians(np.frombuffer(rows.angle, np.float64))
    half = (
        np.asarray([lengths.get(t, 4.6) / 2.0 for t in rows.agent_types], np.float64)[agent]
        if len(agent)
        else np.zeros(0)
    )
    x = np.frombuffer(rows.x, np.float64) - half * np.sin(angle)
    y = np.frombuffer(rows.y, np.float64) - half * np.cos(angle)
    yaw = np.mod(math.pi / 2 - angle + math.pi, 2 * math.pi) - math.pi  # radians(90 - angle) in [-pi, pi)
    order = np.lexsort((agent, step))
    return Tracks(
        rows.agent_ids, rows.agent_types, rows.lanes, step[order], agent[order], x[order], y[order],
        yaw[order], np.frombuffer(rows.speed, np.float32)[order], np.frombuffer(rows.lane, np.int32)[order],
    )
