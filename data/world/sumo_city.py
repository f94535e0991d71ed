"""One simulated city: a ``netgenerate`` network, seeded demand, a bounded SUMO run, parsed tracks.

Everything here is deterministic for a given (city, preset, seed): netgenerate and SUMO are seeded,
demand is drawn from ``random.Random(seed)``, and nothing depends on wall-clock time or hash order.
"""

from __future__ import annotations

import csv
import hashlib
import math
import random
import shutil
import subprocess
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .presets import MAP_EXTENTS, CitySpec, WorldPreset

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


class SumoError(RuntimeError):
    """A SUMO tool is missing or failed; the message says which and how to fix it."""


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary (``sumo``, ``netgenerate``, ``netconvert``); clear error when missing."""
    found = shutil.which(name)
    if found is None:
        try:
            import sumo  # eclipse-sumo wheel

            candidate = Path(sumo.SUMO_HOME) / "bin" / name
            if candidate.exists():
                found = str(candidate)
        except ImportError:
            pass
    if found is None:
        raise SumoError(
            f"SUMO binary {name!r} not found on PATH or in the eclipse-sumo package; "
            "install it with `pip install eclipse-sumo sumolib` (or `make setup`) and make sure "
            "the venv's bin folder is on PATH"
        )
    return found


def sumo_version() -> str:
    """The SUMO version string, e.g. ``1.28.0``."""
    out = subprocess.run([sumo_binary("sumo"), "--version"], capture_output=True, text=True, check=False)
    first = (out.stdout or "").splitlines()[0] if out.stdout else ""
    return first.rsplit(" ", 1)[-1] if first else "unknown"


def _run(cmd: list[str], cwd: Path, what: str) -> None:
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        lines = [ln.strip() for ln in (proc.stderr or proc.stdout).strip().splitlines() if ln.strip()]
        last = lines[-1] if lines else "no output"
        raise SumoError(
            f"{what} failed (exit {proc.returncode}: {last}); run `{' '.join(cmd)}` in {cwd} to see "
            "its whole output, and check that eclipse-sumo is the version in pyproject.toml"
        )


# A city's network is usable when its largest strongly connected vehicle part holds at least this share
# of its vehicle lanes and at least MIN_CORE_EDGES vehicle edges; otherwise it is regenerated (another
# derived netgenerate seed) up to NET_ATTEMPTS times, and the best attempt is pruned to that part.
MIN_CONNECTED_SHARE = 0.9
MIN_CORE_EDGES = 12
NET_ATTEMPTS = 6
# Turnarounds only where a road ends: every dead end can be left again, and no U-turn is offered at
# ordinary junctions (plain --no-turnarounds makes each dead end a trap).
TURNAROUND_ARGS = ("--no-turnarounds.except-deadend",)
# Traffic-light programs by city kind (netgenerate's --tls.default-type).
TLS_TYPE: dict[str, str] = {"grid": "static", "spider": "static", "rand": "static"}
# A network may span up to this many times the preset's city_size a side (random nets are elongated);
# a larger one is generated again with fewer nodes.
FIT_SLACK = 1.5


@dataclass(frozen=True)
class Connectivity:
    """Strong connectivity of a network's vehicle edges (normal edges with a passenger lane)."""

    edges: tuple[str, ...]  # every vehicle edge, sorted
    core: frozenset[str]  # the edges of the largest strongly connected part
    lanes: int  # vehicle lanes of all vehicle edges
    core_lanes: int  # vehicle lanes of the core's edges

    @property
    def share(self) -> float:
        """Fraction of the vehicle lanes that lie on the core (0 for a network without vehicle lanes)."""
        return self.core_lanes / self.lanes if self.lanes else 0.0

    @property
    def usable(self) -> bool:
        return self.share >= MIN_CONNECTED_SHARE and len(self.core) >= MIN_CORE_EDGES


def vehicle_edges(net: Any) -> list[Any]:
    """Normal (non-internal) edges with at least one passenger lane, sorted by id."""
    return sorted(
        (
            e
            for e in net.getEdges()
            if e.getFunction() == "" and any(lane.allows("passenger") for lane in e.getLanes())
        ),
        key=lambda e: e.getID(),
    )


def vehicle_connectivity(net: Any) -> Connectivity:
    """Largest strongly connected part of the vehicle-edge graph (edge -> edge over passenger connections)."""
    edges = vehicle_edges(net)
    succ = {
        e.getID(): sorted(
            t.getID()
            for t, conns in e.getOutgoing().items()
            if any(c.getFromLane().allows("passenger") and c.getToLane().allows("passenger") for c in conns)
        )
        for e in edges
    }
    ids = [e.getID() for e in edges]
    core = _largest_scc(ids, succ)

    def n_lanes(e: Any) -> int:
        return sum(1 for lane in e.getLanes() if lane.allows("passenger"))

    return Connectivity(
        tuple(ids),
        frozenset(core),
        sum(n_lanes(e) for e in edges),
        sum(n_lanes(e) for e in edges if e.getID() in core),
    )


def network_seed(seed: int, location: str, attempt: int = 0) -> int:
    """netgenerate's ``--seed`` for a city: derived from (world seed, location, attempt), in [0, 2**31).

    Each map location gets its own layout even where two cities share a kind and a size.
    """
    digest = hashlib.md5(f"parallelnet-world/{seed}/{location}/net/{attempt}".encode()).hexdigest()
    return int(digest[:8], 16) % (2**31)


@dataclass
class CityNetwork:
    """A generated network placed inside its map location's extent."""

    spec: CitySpec
    net_file: Path
    offset: tuple[float, float]
    bounds: tuple[float, float, float, float]  # xmin, ymin, xmax, ymax in global (map) metres
    net_seed: int = 0  # netgenerate --seed of the attempt that was kept
    attempts: int = 1  # netgenerate runs until a usable network came out (or NET_ATTEMPTS)
    pruned_edges: int = 0  # vehicle edges outside the connected core removed (0 unless no attempt was usable)
    connectivity: Connectivity | None = None  # of the final network

    def summary(self) -> dict[str, Any]:
        """What ``world.json`` records about the network (all plain numbers)."""
        conn = self.connectivity
        assert conn is not None
        return {
            "net_seed": self.net_seed,
            "net_attempts": self.attempts,
            "pruned_edges": self.pruned_edges,
            "vehicle_edges": len(conn.edges),
            "connected_edges": len(conn.core),
            "vehicle_lanes": conn.lanes,
            "connected_share": round(conn.share, 4),
        }


def layout_fingerprint(net_file: Path) -> str:
    """Hash of the network's junction positions relative to its south-west corner (offset-independent).

    Two cities with the same fingerprint have the same road layout.
    """
    import sumolib

    net = sumolib.net.readNet(str(net_file))
    x0, y0 = net.getBoundary()[:2]
    pts = sorted((round(n.getCoord()[0] - x0, 1), round(n.getCoord()[1] - y0, 1)) for n in net.getNodes())
    return hashlib.md5(repr(pts).encode()).hexdigest()


def _netgenerate_args(spec: CitySpec, size: float, rng: random.Random, shrink: float) -> list[str]:
    s = size * shrink
    if spec.kind == "grid":
        length = rng.uniform(142.0, 188.0)
        n = max(3, int(s / length) + 1)
        return [
            "--grid",
            "--grid.number",
            str(n),
            "--grid.length",
            f"{length:.2f}",
            "--grid.attach-length",
            "0",
        ]
    if spec.kind == "spider":
        radius = rng.uniform(112.0, 140.0)
        circles = max(2, int(s / (2.0 * radius)))
        return [
            "--spider",
            "--spider.arm-number",
            str(rng.choice([5, 6, 7])),
            "--spider.circle-number",
            str(circles),
            "--spider.space-radius",
            f"{radius:.2f}",
            "--spider.omit-center",
        ]
    if spec.kind == "rand":
        # A random net grows like a random tree, so its extent grows faster than sqrt(nodes): with
        # roads of 112-266 m, 8 nodes span about 520 m, 17 about 800 m, 43 about 1400 m.
        iterations = max(8, round(8 * (s / 520.0) ** 1.7))
        return [
            "--rand",
            "--rand.iterations",
            str(iterations),
            "--rand.min-distance",
            "112",
            "--rand.max-distance",
            "266",
            "--rand.min-angle",
            "55",
            "--random-lanenumber",
        ]
    raise ValueError(f"unknown city kind {spec.kind!r}")


def _netgenerate(
    spec: CitySpec,
    size: float,
    limits: tuple[float, float],
    net_seed: int,
    attempt: int,
    seed: int,
    raw: Path,
) -> tuple[float, float, float, float] | None:
    """One netgenerate attempt, shrunk until it fits ``limits`` (w, h).

    :return: its boundary (xmin, ymin, xmax, ymax), or None if it never fits.
    """
    import sumolib

    shrink = 1.0
    for _ in range(10):
        args = _netgenerate_args(spec, size, random.Random(f"{seed}/{spec.location}/shape/{attempt}"), shrink)
        common = [
            "--default.lanenumber",
            str(spec.max_lanes),
            "--default.speed",
            f"{spec.speed}",
            "--sidewalks.guess",
            "--sidewalks.guess.max-speed",
            "20",
            "--crossings.guess",
            "--tls.guess",
            "--tls.cycle.time",
            "60",
            *TURNAROUND_ARGS,
            "--junctions.corner-detail",
            "5",
            "--seed",
            str(net_seed),
            "-o",
            str(raw),
        ]
        if spec.lefthand:
            common.append("--lefthand")
        common += ["--tls.default-type", TLS_TYPE[spec.kind]]
        _run([sumo_binary("netgenerate"), *args, *common], raw.parent, f"netgenerate for {spec.location}")
        b = sumolib.net.readNet(str(raw)).getBoundary()
        cap = size * FIT_SLACK
        if b[2] - b[0] <= min(cap, limits[0]) and b[3] - b[1] <= min(cap, limits[1]):
            return (b[0], b[1], b[2], b[3])
        shrink *= 0.9
    return None


def _place(raw: Path, out: Path, dx: float, dy: float, remove: list[str], what: str) -> None:
    """netconvert: shift by (dx, dy) and drop the ``remove`` edges (dead ends get turnarounds again)."""
    cmd = [
        sumo_binary("netconvert"),
        "-s",
        str(raw),
        "--offset.disable-normalization",
        "--offset.x",
        f"{dx:.3f}",
        "--offset.y",
        f"{dy:.3f}",
        "-o",
        str(out),
    ]
    if remove:
        lst = out.parent / "remove-edges.txt"
        lst.write_text("\n".join(remove) + "\n")
        cmd += ["--remove-edges.input-file", str(lst), *TURNAROUND_ARGS]
    _run(cmd, out.parent, what)


@dataclass(frozen=True)
class RawNetwork:
    """The netgenerate attempt ``choose_network`` kept (not yet placed in the map extent)."""

    path: Path
    net_seed: int
    attempts: int  # netgenerate attempts run
    bounds: tuple[float, float, float, float]
    connectivity: Connectivity


def _fit(spec: CitySpec, preset: WorldPreset) -> tuple[float, float, float, float]:
    """(size, max width, max height, margin) of ``spec``'s network for ``preset``."""
    extent_w, extent_h = MAP_EXTENTS[spec.location]
    margin = 100.0
    max_w, max_h = extent_w - 2 * margin - 25.0, extent_h - 2 * margin - 25.0  # room for the jitter
    return min(preset.city_size, max_w, max_h), max_w, max_h, margin


def choose_network(spec: CitySpec, preset: WorldPreset, seed: int, workdir: Path) -> RawNetwork:
    """The network stage before placement: netgenerate attempts until one is usable.

    Attempt ``k`` runs netgenerate with ``network_seed(seed, location, k)`` (and its own shape draws);
    the first attempt whose largest strongly connected vehicle part is usable (``Connectivity.usable``)
    is kept, else, after ``NET_ATTEMPTS``, the attempt with the largest core. Deterministic in
    (spec, preset, seed). ``SumoError`` (one line) when no attempt fits the map extent.
    """
    import sumolib

    size, max_w, max_h, margin = _fit(spec, preset)
    best: RawNetwork | None = None
    for attempt in range(NET_ATTEMPTS):
        net_seed = network_seed(seed, spec.location, attempt)
        raw = workdir / f"raw-{attempt}.net.xml"
        bounds = _netgenerate(spec, size, (max_w, max_h), net_seed, attempt, seed, raw)
        if bounds is None:
            continue
        conn = vehicle_connectivity(sumolib.net.readNet(str(raw)))
        if best is None or conn.usable or conn.core_lanes > best.connectivity.core_lanes:
            best = RawNetwork(raw, net_seed, attempt + 1, bounds, conn)
        if conn.usable:
            break
    if best is None:
        extent_w, extent_h = MAP_EXTENTS[spec.location]
        raise SumoError(
            f"no {spec.kind} network of the {preset.name!r} preset (city_size {preset.city_size:.0f} m) "
            f"fits the {spec.location} map extent ({extent_w} x {extent_h} m with a {margin:.0f} m "
            "margin); lower the preset's city_size"
        )
    return RawNetwork(best.path, best.net_seed, attempt + 1, best.bounds, best.connectivity)


def generate_network(spec: CitySpec, preset: WorldPreset, seed: int, workdir: Path) -> CityNetwork:
    """A usable network for ``spec``: ``choose_network``, pruned to its connected core when no attempt
    was usable, then shifted into the map extent by a non-round offset. Deterministic in (spec, preset,
    seed).
    """
    import sumolib

    rng = random.Random(f"{seed}/{spec.location}/net")
    raw = choose_network(spec, preset, seed, workdir)
    _size, _w, _h, margin = _fit(spec, preset)
    b = raw.bounds
    # A non-round offset: axis-aligned roads must never sit on round coordinates (see the devkit notes).
    dx = margin + rng.uniform(0.0, 20.0) + 0.37 - b[0]
    dy = margin + rng.uniform(0.0, 20.0) + 0.61 - b[1]
    offset = (dx, dy)
    net_file = workdir / "city.net.xml"
    source, conn, pruned = raw.path, raw.connectivity, 0
    remove = [] if conn.usable else sorted(set(conn.edges) - conn.core)
    for _round in range(3):  # pruning can leave new dead ends; each round keeps the core of the last
        _place(source, net_file, dx, dy, remove, f"netconvert (offset) for {spec.location}")
        pruned += len(remove)
        net = sumolib.net.readNet(str(net_file))
        conn = vehicle_connectivity(net)
        remove = [] if conn.usable else sorted(set(conn.edges) - conn.core)
        if not remove:
            break
        source = workdir / "pruned.net.xml"
        net_file.rename(source)
        dx = dy = 0.0  # already placed
    if len(conn.core) < 2:
        raise SumoError(
            f"the {spec.location} network has no two connected roads after {NET_ATTEMPTS} netgenerate "
            f"attempts (largest connected part: {len(conn.core)} edges); raise the preset's city_size"
        )
    for stale in [*workdir.glob("raw-*.net.xml"), workdir / "pruned.net.xml"]:
        stale.unlink(missing_ok=True)
    nb = net.getBoundary()
    return CityNetwork(
        spec,
        net_file,
        offset,
        (nb[0], nb[1], nb[2], nb[3]),
        net_seed=raw.net_seed,
        attempts=raw.attempts,
        pruned_edges=pruned,
        connectivity=conn,
    )


def _largest_scc(nodes: list[str], succ: dict[str, list[str]]) -> set[str]:
    """Largest strongly connected component (iterative Tarjan), so every trip inside it is routable."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    best: set[str] = set()
    counter = 0
    for root in nodes:
        if root in index:
            continue
        work = [(root, iter(succ.get(root, ())))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            advanced = False
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(succ.get(w, ()))))
                    advanced = True
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            if advanced:
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > len(best):
                    best = comp
    return best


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
        (
            e
            for e in net.getEdges()
            if e.getFunction() == ""
            and any(lane.allows("pedestrian") and not lane.allows("passenger") for lane in e.getLanes())
        ),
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
    centres = {e.getID(): _midpoint(e) for e in trip_edges}
    ped_centres = {e.getID(): _midpoint(e) for e in ped_edges}

    lines = ["<routes>"]
    for vid, (_cat, vclass, length, width, height, speed_factor, extra) in VTYPES.items():
        lines.append(
            f'  <vType id="{vid}" vClass="{vclass}" length="{length}" width="{width}" '
            f'height="{height}" speedFactor="{speed_factor}" {extra}/>'
        )
    events: list[tuple[float, int, str]] = []
    kinds = [k for k, _ in VEHICLE_MIX]
    weights = [w for _, w in VEHICLE_MIX]
    parking: set[str] = set()
    t, i = 0.0, 0
    # Early burst fills the city before the warm-up ends; then a steady stream.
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
        t += rng.expovariate(1.0 / veh_period) * (0.5 if t < preset.warmup_s * 0.5 else 1.0)
    if len(ped_edges) >= 2:
        t, i = 0.0, 0
        while t < sim_end - 30.0:
            a = rng.choice(ped_edges)
            z = _destination(a, ped_edges, ped_centres, rng)
            events.append(
                (
                    t,
                    1,
                    f'<person id="p{i}" type="ped" depart="{t:.1f}" departPos="random">'
                    f'<personTrip from="{a.getID()}" to="{z.getID()}"/></person>',
                )
            )
            i += 1
            t += rng.expovariate(1.0 / ped_period)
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


def run_sumo(
    city: CityNetwork, routes: Path, parking: Path, seed: int, sim_end: float, workdir: Path
) -> Tracks:
    """Simulate ``sim_end`` seconds at 0.5 s steps and return box-centre tracks.

    SUMO reports the front bumper; the centre is shifted back half the vType length along the heading.
    A track that disappears and reappears, or jumps further than its speed explains (a teleport after
    a jam), is split into separate agents.
    """
    fcd = workdir / "fcd.csv"
    _run(
        [
            sumo_binary("sumo"),
            "-n",
            str(city.net_file),
            "-r",
            str(routes),
            "-a",
            str(parking),
            "--step-length",
            str(STEP_S),
            "--begin",
            "0",
            "--end",
            f"{sim_end:.1f}",
            "--seed",
            str(seed % (2**31)),
            "--no-step-log",
            "--no-warnings",
            "--ignore-route-errors",
            "--time-to-teleport",
            "90",
            "--max-depart-delay",
            "20",
            "--pedestrian.model",
            "striping",
            "--threads",
            "1",
            *LANE_CHANGE_ARGS,
            "--fcd-output",
            str(fcd),
            "--fcd-output.attributes",
            "x,y,angle,speed,lane,type",
        ],
        workdir,
        f"sumo for {city.spec.location}",
    )
    lengths = {k: v[2] for k, v in VTYPES.items()}
    agent_index: dict[str, int] = {}
    agent_ids: list[str] = []
    agent_types: list[str] = []
    last_step: dict[str, int] = {}
    last_state: dict[str, tuple[float, float, float]] = {}
    segment: dict[str, int] = {}
    lane_index: dict[str, int] = {}
    lanes: list[str] = []
    # Typed arrays, not lists: 8 bytes a value instead of ~32 (a full-preset city has ~10 M rows).
    rows_step, rows_agent, rows_l = array("i"), array("i"), array("i")
    rows_x, rows_y, rows_a, rows_v = array("d"), array("d"), array("d"), array("f")
    with fcd.open(newline="") as fh:
        reader = csv.reader(fh, delimiter=";")
        header = next(reader)
        col = {name: i for i, name in enumerate(header)}
        ci, cx, cy = col["vehicle_id"], col["vehicle_x"], col["vehicle_y"]
        ca, ct, cv, cl = col["vehicle_angle"], col["vehicle_type"], col["vehicle_speed"], col["vehicle_lane"]
        ctime = col["timestep_time"]
        for r in reader:
            if len(r) <= cl or not r[ci]:
                continue
            sid = r[ci]
            step = int(round(float(r[ctime]) / STEP_S))
            fx, fy, speed = float(r[cx]), float(r[cy]), float(r[cv])
            prev = last_step.get(sid)
            if prev is not None:
                px, py, pv = last_state[sid]
                # A gap (teleport off the network) or a jump no speed explains (a teleport to the next
                # free lane after a jam) ends the track: what follows is a new agent.
                if step != prev + 1 or math.hypot(fx - px, fy - py) > STEP_S * max(pv, speed) + 4.0:
                    segment[sid] = segment.get(sid, 0) + 1
            last_step[sid] = step
            last_state[sid] = (fx, fy, speed)
            key = f"{sid}#{segment.get(sid, 0)}"
            ai = agent_index.get(key)
            if ai is None:
                ai = agent_index[key] = len(agent_ids)
                agent_ids.append(key)
                agent_types.append(r[ct])
            lane_name = r[cl]
            if lane_name:
                li = lane_index.get(lane_name)
                if li is None:
                    li = lane_index[lane_name] = len(lanes)
                    lanes.append(lane_name)
            else:
                li = -1
            rows_step.append(step)
            rows_agent.append(ai)
            rows_x.append(fx)
            rows_y.append(fy)
            rows_a.append(float(r[ca]))
            rows_v.append(speed)
            rows_l.append(li)
    step = np.frombuffer(rows_step, np.int32)
    agent = np.frombuffer(rows_agent, np.int32)
    angle = np.radians(np.frombuffer(rows_a, np.float64))
    half = (
        np.asarray([lengths.get(t, 4.6) / 2.0 for t in agent_types], np.float64)[agent]
        if len(agent)
        else np.zeros(0)
    )
    x = np.frombuffer(rows_x, np.float64) - half * np.sin(angle)
    y = np.frombuffer(rows_y, np.float64) - half * np.cos(angle)
    yaw = np.mod(math.pi / 2 - angle + math.pi, 2 * math.pi) - math.pi  # radians(90 - angle) in [-pi, pi)
    order = np.lexsort((agent, step))
    return Tracks(
        agent_ids,
        agent_types,
        lanes,
        step[order],
        agent[order],
        x[order],
        y[order],
        yaw[order],
        np.frombuffer(rows_v, np.float32)[order],
        np.frombuffer(rows_l, np.int32)[order],
    )
