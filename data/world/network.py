"""A city's road network: netgenerate, seeded per location, kept to its connected core.

``generate_network`` draws a netgenerate network from a seed derived from the world seed and the map
location (so every city has its own topology), keeps turnarounds at dead ends only, regenerates
(deterministically, with the next derived seed) a network whose largest strongly connected vehicle
component is too small, prunes what cannot be reached, and places the result inside the location's
map extent. Also: finding the SUMO binaries and running them with one-line errors.
"""

from __future__ import annotations

import hashlib
import random
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .presets import MAP_EXTENTS, CitySpec, WorldPreset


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


def run_tool(cmd: list[str], cwd: Path, what: str) -> None:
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
        run_tool([sumo_binary("netgenerate"), *args, *common], raw.parent, f"netgenerate for {spec.location}")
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
    run_tool(cmd, out.parent, what)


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
