"""Every seed builds: connected, distinct cities over many seeds, repaired geometry, another seed passes
--check.

The network-stage test runs the real netgenerate (no SUMO simulation) for 30 seeds drawn at random
from [0, 2**40); the sweep builds one of them through the whole pipeline and the devkit-based check.
"""

from __future__ import annotations

import json
import math
import random
import subprocess
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon, box

from data.world import network
from data.world.map_export import GeometryRepairs, export_map, swept_centres
from data.world.network import (
    MIN_CONNECTED_SHARE,
    choose_network,
    generate_network,
    layout_fingerprint,
    sumo_binary,
    vehicle_connectivity,
)
from data.world.presets import CITIES, LOCATIONS, get_preset
from data.world.tokens import TokenFactory
from tests.conftest import needs_sumo

# Seeds nobody chose: 30 draws from [0, 2**40), fixed so the test is deterministic.
_DRAW = random.Random("test_world_seeds")
SEEDS = [_DRAW.randrange(2**40) for _ in range(30)]


def _network_stage(seed: int, root: Path) -> dict[str, network.RawNetwork]:
    out = {}
    for location in LOCATIONS:
        wdir = root / str(seed) / location
        wdir.mkdir(parents=True)
        out[location] = choose_network(CITIES[location], get_preset("mini"), seed, wdir)
    return out


@needs_sumo
def test_network_stage_connected_and_distinct_over_30_seeds(tmp_path: Path) -> None:
    kinds = {CITIES[loc].kind for loc in LOCATIONS}
    assert kinds == {"grid", "spider", "rand"}  # every city kind is covered, 30 seeds each
    with ThreadPoolExecutor(2) as pool:  # netgenerate subprocesses: two at a time on two cores
        stages = list(pool.map(lambda s: _network_stage(s, tmp_path), SEEDS))
    shares = []
    for seed, nets in zip(SEEDS, stages, strict=True):
        for location, raw in nets.items():
            conn = raw.connectivity
            shares.append(conn.share)
            assert conn.usable, (seed, location, conn.share, len(conn.core))
            assert conn.share >= MIN_CONNECTED_SHARE
        # the two random cities get their own netgenerate seeds and layouts
        a, b = nets["singapore-onenorth"], nets["singapore-queenstown"]
        assert a.net_seed != b.net_seed
        assert layout_fingerprint(a.path) != layout_fingerprint(b.path), seed
    assert len(set(SEEDS)) == 30 and len(shares) == 30 * len(LOCATIONS)


@needs_sumo
def test_unusable_networks_are_pruned_to_their_connected_core(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Without turnarounds every dead end of a random net is a trap: the connected core is a fraction of
    # the roads (the failure of issue 13). No attempt is usable, so the best one is pruned to its core.
    monkeypatch.setattr(network, "TURNAROUND_ARGS", ("--no-turnarounds",))
    monkeypatch.setattr(network, "NET_ATTEMPTS", 2)
    spec, preset = CITIES["singapore-onenorth"], get_preset("mini")
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    raw = choose_network(spec, preset, 11, tmp_path / "a")
    assert not raw.connectivity.usable and raw.attempts == 2
    city = generate_network(spec, preset, 11, tmp_path / "b")
    conn = city.connectivity
    assert conn is not None and city.pruned_edges > 0 and city.attempts == 2
    assert conn.share == 1.0 and len(conn.core) >= 2  # what is left is all connected
    assert city.pruned_edges == len(set(raw.connectivity.edges) - raw.connectivity.core)
    import sumolib

    again = vehicle_connectivity(sumolib.net.readNet(str(city.net_file)))
    assert again.core == conn.core
    summary = city.summary()
    assert summary["connected_share"] == 1.0 and summary["pruned_edges"] == city.pruned_edges


def test_geometry_repairs_never_raise() -> None:
    bowtie = Polygon([(0, 0), (2, 2), (2, 0), (0, 2)])  # a self-intersecting junction shape
    square = box(0.5, 0.5, 1.5, 1.5)
    with pytest.raises(shapely.errors.GEOSException, match="side location conflict"):
        bowtie.difference(square)  # what map export used to do with such a shape
    rep = GeometryRepairs()
    out = rep.difference(bowtie, square)
    assert rep.topology_retries == 1 and out.is_valid
    assert out.area == pytest.approx(shapely.make_valid(bowtie).difference(square).area, abs=1e-3)
    fixed = rep.valid(bowtie)
    assert rep.invalid_polygons == 1 and fixed.is_valid and fixed.area == pytest.approx(2.0)
    assert rep.valid(square) is square and rep.invalid_polygons == 1  # valid shapes pass untouched
    assert rep.as_dict() == {"invalid_polygons": 1, "topology_retries": 1}


@needs_sumo
def test_map_export_repairs_an_invalid_junction_shape(tmp_path: Path) -> None:
    # A real SUMO network whose T junction has a self-intersecting (bow-tie) custom shape.
    (tmp_path / "n.nod.xml").write_text(
        '<nodes><node id="A" x="0.37" y="0.61"/><node id="B" x="200.37" y="0.61"/>'
        '<node id="C" x="100.37" y="100.61"/><node id="J" x="100.37" y="0.61" '
        'shape="90.37,-9.39 110.37,10.61 110.37,-9.39 90.37,10.61"/></nodes>'
    )
    edges = [("A", "J", 2), ("J", "A", 2), ("J", "B", 2), ("B", "J", 2), ("J", "C", 1), ("C", "J", 1)]
    (tmp_path / "n.edg.xml").write_text(
        "<edges>"
        + "".join(f'<edge id="{a}{b}" from="{a}" to="{b}" numLanes="{n}" speed="13.9"/>' for a, b, n in edges)
        + "</edges>"
    )
    net = tmp_path / "bow.net.xml"
    subprocess.run(
        [sumo_binary("netconvert"), "-n", "n.nod.xml", "-e", "n.edg.xml", "--sidewalks.guess",
         "--crossings.guess", "--offset.disable-normalization", "-o", str(net)],
        cwd=tmp_path, check=True, capture_output=True,
    )  # fmt: skip
    js, geo = export_map(net, "singapore-onenorth", (1585.6, 2025.0), TokenFactory(0), vehicle_lengths=None)
    assert geo["repairs"]["invalid_polygons"] >= 1
    assert geo["drivable"].is_valid and geo["drivable"].area > 0
    junctions = [r for r in js["road_segment"] if r["is_intersection"]]
    assert junctions  # the repaired junction is still mapped
    nodes = {n["token"]: (n["x"], n["y"]) for n in js["node"]}
    for rec in js["drivable_area"]:
        for ptok in rec["polygon_tokens"]:
            poly = next(p for p in js["polygon"] if p["token"] == ptok)
            ring = [nodes[t] for t in poly["exterior_node_tokens"]]
            assert Polygon(ring).is_valid


def test_swept_centres_hold_every_shorter_vehicle_through_a_turn() -> None:
    # 20 m straight, a 90-degree left arc of radius 8 m, 20 m straight: the box centre of a vehicle
    # whose front and back bumpers are on the path lies on the chord between them.
    r, cx, cy = 8.0, 20.0, 8.0
    arc = [(cx + r * math.cos(t), cy + r * math.sin(t)) for t in np.linspace(-math.pi / 2, 0.0, 30)]
    path = [(0.0, 0.0), *arc, (28.0, 28.0)]
    region = shapely.union_all(swept_centres(path, 11.5))
    assert region.area > 5.0
    inside = shapely.prepared.prep(region.buffer(0.05))
    line = LineString(path)
    for length in (4.6, 8.5, 11.5):
        # centres while both bumpers are on the arc: R cos(L / 2R) from the arc's centre (exact geometry)
        theta0 = -math.pi / 2 + length / r
        for theta in np.linspace(theta0, 0.0, 20):
            mid = theta - length / (2 * r)
            p = (
                cx + r * math.cos(length / (2 * r)) * math.cos(mid),
                cy + r * math.cos(length / (2 * r)) * math.sin(mid),
            )
            assert inside.contains(shapely.Point(p)), (length, theta)
            assert line.distance(shapely.Point(p)) > 0.2  # off the centreline: the lane alone would miss it
    assert swept_centres([(0.0, 0.0), (50.0, 0.0)], 11.5) == []  # a straight road sweeps nothing extra


def test_vehicle_box_centres_stay_on_the_drivable_area(mini_world: Path) -> None:
    # Every annotated car, truck and bus centre of the world, not only the challenge agents, lies on the
    # drivable area (buses cutting junction corners used to cross the kerb).
    from nuscenes.map_expansion.map_api import NuScenesMap

    from data.nuscenes_io import open_nuscenes

    nusc, _ = open_nuscenes(mini_world, "v1.0-mini")
    drivable = {}
    for loc in LOCATIONS:
        m = NuScenesMap(str(mini_world), map_name=loc)
        drivable[loc] = shapely.union_all(
            [m.extract_polygon(p) for d in m.drivable_area for p in d["polygon_tokens"]]
        )
    loc_of_scene = {s["token"]: nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    pts: dict[str, list[tuple[float, float]]] = {loc: [] for loc in LOCATIONS}
    for a in nusc.sample_annotation:
        if a["category_name"] in ("vehicle.car", "vehicle.truck", "vehicle.bus.rigid"):
            loc = loc_of_scene[nusc.get("sample", a["sample_token"])["scene_token"]]
            pts[loc].append(tuple(a["translation"][:2]))
    total = sum(len(p) for p in pts.values())
    off = sum(
        int((~shapely.contains_xy(drivable[loc], *np.asarray(p).T)).sum()) for loc, p in pts.items() if p
    )
    assert total > 5000
    assert off <= total * 1e-3, f"{off} of {total} vehicle centres off the drivable area"


@needs_sumo
def test_another_seed_builds_and_passes_check_through_the_sweep(tmp_path: Path) -> None:
    """``parallelnet world --sweep 1 --start S`` builds a seed nobody chose and checks it with the devkit
    (``check_world``): its record holds per city the connected share, net seed, repairs and challenge
    agents, and the GT off-road rate and oracle MR1; a second call resumes (nothing runs again); the
    network stage alone (``--net-only``) for another seed; bad counts and presets exit 2."""
    from launch.cli import main

    seed = SEEDS[0]
    results, work = tmp_path / "sweep.jsonl", tmp_path / "work"
    args = ["world", "--sweep", "1", "--preset", "mini", "--start", str(seed), "--results", str(results)]
    assert main([*args, "--work", str(work), "--keep"]) == 0
    lines = results.read_text().splitlines()
    rec = json.loads(lines[0])
    assert len(lines) == 1 and rec["seed"] == seed and not rec["net_only"]
    assert rec["ok"], rec.get("failures", rec.get("error"))
    cities = rec["cities"]
    assert set(cities) == set(LOCATIONS)
    for loc, c in cities.items():
        assert c["connected_share"] >= MIN_CONNECTED_SHARE and c["challenge_agents"] > 0, loc
    assert cities["singapore-onenorth"]["net_seed"] != cities["singapore-queenstown"]["net_seed"]
    assert rec["gt_offroad"] <= 0.01 and 0.5 <= rec["oracle_mr1"] <= 0.95
    built = json.loads((work / f"mini-seed{seed}" / "world.json").read_text())  # --keep kept it
    for loc, c in built["cities"].items():
        assert set(c["repairs"]) == {"invalid_polygons", "topology_retries"}, loc
        assert sum(c["repairs"].values()) == cities[loc]["repairs"], loc
    assert main(args) == 0  # resumed: nothing to run again
    assert results.read_text().splitlines() == lines

    net = tmp_path / "net.jsonl"
    assert main(["world", "--sweep", "1", "--preset", "mini", "--start", str(SEEDS[1]), "--net-only",
                 "--results", str(net), "--work", str(tmp_path / "net-work")]) == 0
    rec = json.loads(net.read_text().splitlines()[0])
    assert rec["seed"] == SEEDS[1] and rec["net_only"] and rec["ok"] and set(rec["cities"]) == set(LOCATIONS)
    assert all(c["connected_share"] >= MIN_CONNECTED_SHARE for c in rec["cities"].values())
    assert main(["world", "--sweep", "0", "--preset", "mini"]) == 2
    assert main(["world", "--sweep", "1", "--preset", "huge"]) == 2
