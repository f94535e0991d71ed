"""A SUMO network as a nuScenes map-expansion JSON (version "1.3").

Layers written from the network (everything in global map metres):
- ``lane``: normal vehicle lanes (buffered centreline polygon + straight-piece ``arcline_path_3``);
- ``lane_connector``: junction internal lanes (the turning paths), with arclines;
- ``connectivity``: lane -> connector -> lane, from SUMO's connections;
- ``drivable_area``: union of lanes, connectors and junction shapes minus walking areas (holes allowed);
- ``road_segment``: one per road (union of its lanes) and one per junction (``is_intersection``);
- ``ped_crossing``: crossing edges; ``walkway``: sidewalks and walking areas;
- ``stop_line``: at the end of traffic-light-controlled lanes.
Every other layer is present and empty. Polylines become chains of straight ``LSR`` pieces, which the
devkit's ``discretize_lane`` reproduces exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from .map_geometry import (
    GeometryRepairs,
    arcline_pieces,
    connection_paths,
    cross_line,
    dedupe,
    lane_strip,
    largest_polygon,
    round_mm,
    swept_centres,
    valid_polygons,
)
from .tokens import TokenFactory

POLYGON_LAYERS = (
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "lane_connector",
)
LINE_LAYERS = ("road_divider", "lane_divider", "traffic_light")
# Every key of a map-expansion JSON the devkit's NuScenesMap reads (lists, then the two dicts).
MAP_KEYS = ("polygon", "line", "node", *POLYGON_LAYERS, *LINE_LAYERS, "arcline_path_3", "connectivity")


@dataclass
class MapBuilder:
    """Accumulates map-expansion records with seeded tokens."""

    tokens: TokenFactory
    location: str
    canvas_edge: tuple[float, float]
    layers: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    arclines: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    connectivity: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    _count: int = 0

    def __post_init__(self) -> None:
        for name in ("polygon", "line", "node", *POLYGON_LAYERS, *LINE_LAYERS):
            self.layers[name] = []

    def _tok(self, kind: str) -> str:
        self._count += 1
        return self.tokens.token("map", self.location, kind, self._count)

    def _ring(self, coords: Any) -> list[str]:
        pts = list(coords)[:-1]  # shapely rings are closed; nuScenes node lists are not
        out = []
        for x, y in pts:
            t = self._tok("node")
            self.layers["node"].append({"token": t, "x": round_mm(x), "y": round_mm(y)})
            out.append(t)
        return out

    def polygon(self, poly: Polygon) -> str:
        t = self._tok("polygon")
        self.layers["polygon"].append(
            {
                "token": t,
                "exterior_node_tokens": self._ring(poly.exterior.coords),
                "holes": [{"node_tokens": self._ring(r.coords)} for r in poly.interiors],
            }
        )
        return t

    def line(self, pts: list[tuple[float, float]]) -> str:
        t = self._tok("line")
        nodes = []
        for x, y in pts:
            n = self._tok("node")
            self.layers["node"].append({"token": n, "x": round_mm(x), "y": round_mm(y)})
            nodes.append(n)
        self.layers["line"].append({"token": t, "node_tokens": nodes})
        return t

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"version": "1.3", "canvas_edge": [self.canvas_edge[0], self.canvas_edge[1]]}
        out.update(self.layers)
        out["arcline_path_3"] = self.arclines
        out["connectivity"] = self.connectivity
        return out


@dataclass
class NetLanes:
    """The strips of one SUMO network, read once: vehicle lanes (by lane id) and the walkable pieces."""

    poly: dict[str, Polygon] = field(default_factory=dict)
    shape: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    width: dict[str, float] = field(default_factory=dict)
    edge: dict[str, str] = field(default_factory=dict)
    internal: set[str] = field(default_factory=set)  # junction internal lanes (the connectors)
    walk_polys: list[Polygon] = field(default_factory=list)
    sidewalk_polys: list[Polygon] = field(default_factory=list)
    crossing: list[tuple[str, Polygon]] = field(default_factory=list)  # (crossing edge id, strip)


def is_vehicle_lane(lane: Any) -> bool:
    return lane.allows("passenger") or lane.allows("bus") or lane.allows("truck")


def read_lanes(net: Any, rep: GeometryRepairs) -> NetLanes:
    """Every lane of ``net`` as a polygon strip, sorted by edge id, by its role."""
    out = NetLanes()
    for edge in sorted(net.getEdges(withInternal=True), key=lambda e: e.getID()):
        fn = edge.getFunction()
        for lane in edge.getLanes():
            shape = [(float(x), float(y)) for x, y in lane.getShape()]
            if fn in ("", "internal") and is_vehicle_lane(lane):
                poly = lane_strip(shape, lane.getWidth())
                if poly is None or len(arcline_pieces(shape)) == 0:
                    continue
                out.poly[lane.getID()] = poly
                out.shape[lane.getID()] = shape
                out.width[lane.getID()] = lane.getWidth()
                out.edge[lane.getID()] = edge.getID()
                if fn == "internal":
                    out.internal.add(lane.getID())
            elif fn == "" and lane.allows("pedestrian"):
                poly = lane_strip(shape, lane.getWidth())
                if poly is not None:
                    out.sidewalk_polys.append(poly)
            elif fn == "crossing":
                poly = lane_strip(shape, lane.getWidth())
                if poly is not None:
                    out.crossing.append((edge.getID(), poly))
            elif fn == "walkingarea":
                pts = dedupe(shape)
                poly = (largest_polygon(rep.valid(Polygon(pts))) if len(pts) >= 3
                        else lane_strip(shape, lane.getWidth()))
                if poly is not None:
                    out.walk_polys.append(poly)
    return out


def swept_by_vehicles(net: Any, lanes: NetLanes, vehicle_lengths: dict[str, float] | None) -> list[Polygon]:
    """The regions the box centres of the longest vehicles allowed sweep through every turn and curve."""
    swept: list[Polygon] = []
    if not vehicle_lengths:
        return swept
    reach = max(vehicle_lengths.values())

    def design_length(ids: list[str]) -> float:
        allowed = [net.getLane(i) for i in ids]
        fits = (n for vc, n in vehicle_lengths.items() if all(ln.allows(vc) for ln in allowed))
        return max(fits, default=0.0)

    for ids, path in connection_paths(net, set(lanes.poly), reach):
        swept += swept_centres(path, design_length(ids))
    for lid in sorted(set(lanes.poly) - lanes.internal):  # curved roads (the spider's rings) too
        swept += swept_centres(lanes.shape[lid], design_length([lid]))
    return swept


def junction_polygons(net: Any, rep: GeometryRepairs, walk_union: Any) -> dict[str, Polygon]:
    """node id -> its junction shape less the walking areas, for junctions that vehicles use."""
    out: dict[str, Polygon] = {}
    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        shape = dedupe([(float(x), float(y)) for x, y in node.getShape()])
        touches_vehicles = any(
            is_vehicle_lane(ln) for e in node.getIncoming() + node.getOutgoing() for ln in e.getLanes()
        )
        if len(shape) < 3 or not touches_vehicles:
            continue
        poly = largest_polygon(rep.difference(rep.valid(Polygon(shape)), walk_union))
        if poly is not None:
            out[node.getID()] = poly
    return out


def add_drivable_area(mb: MapBuilder, rep: GeometryRepairs, pieces: list[Polygon]) -> list[Polygon]:
    """Lanes + connectors + junction interiors + parking bays, closed over sub-decimetre gaps, with a
    0.3 m gutter so long vehicles' box centres stay on it through tight turns; returns its parts."""
    union = rep.union(pieces)
    union = union.buffer(0.45, join_style="mitre").buffer(-0.15, join_style="mitre").simplify(0.02)
    parts = sorted(valid_polygons(union), key=lambda p: (-p.area, p.bounds))
    for poly in parts:
        t = mb._tok("drivable_area")
        mb.layers["drivable_area"].append({"token": t, "polygon_tokens": [mb.polygon(poly)]})
    return parts


def add_road_segments(
    mb: MapBuilder, rep: GeometryRepairs, lanes: NetLanes, junctions: dict[str, Polygon],
    drivable: list[Polygon],
) -> dict[str, str]:
    """One road segment per road edge (the union of its lanes), one per junction; returns node -> token."""
    drivable_tokens = [r["token"] for r in mb.layers["drivable_area"][-len(drivable):]] if drivable else []
    tree = shapely.STRtree(drivable)

    def add(poly: Polygon, is_intersection: bool) -> str:
        hits = tree.query(poly.representative_point(), predicate="intersects")
        t = mb._tok("road_segment")
        mb.layers["road_segment"].append({
            "token": t, "polygon_token": mb.polygon(poly), "is_intersection": is_intersection,
            "drivable_area_token": drivable_tokens[int(hits[0])] if len(hits) else ""})
        return t

    by_edge: dict[str, list[Polygon]] = {}
    for lid, poly in lanes.poly.items():
        if lid not in lanes.internal:
            by_edge.setdefault(lanes.edge[lid], []).append(poly)
    for eid in sorted(by_edge):
        poly = largest_polygon(rep.union(by_edge[eid]).buffer(0.05, join_style="mitre"))
        if poly is not None:
            add(poly, False)
    return {nid: add(poly, True) for nid, poly in junctions.items()}


def add_lanes(mb: MapBuilder, net: Any, lanes: NetLanes, lane_token: dict[str, str]) -> None:
    """Lanes and lane connectors with their arclines, and a stop line at every traffic-light lane's end."""
    tls_lanes = {conn[0].getID() for tls in net.getTrafficLights() for conn in tls.getConnections()}
    for lid in sorted(lanes.poly):
        shape = lanes.shape[lid]
        poly_t = mb.polygon(lanes.poly[lid])
        if lid in lanes.internal:
            mb.layers["lane_connector"].append({"token": lane_token[lid], "polygon_token": poly_t})
        else:
            w = lanes.width[lid]
            mb.layers["lane"].append({
                "token": lane_token[lid], "polygon_token": poly_t, "lane_type": "CAR",
                "from_edge_line_token": mb.line(cross_line(shape, w, at_end=False)),
                "to_edge_line_token": mb.line(cross_line(shape, w, at_end=True)),
                "left_lane_divider_segments": [], "right_lane_divider_segments": []})
            end = cross_line(shape, w, at_end=True)
            stop = largest_polygon(LineString(end).buffer(0.3, cap_style="flat")) if lid in tls_lanes \
                else None
            if stop is not None:
                mb.layers["stop_line"].append({
                    "token": mb._tok("stop_line"), "polygon_token": mb.polygon(stop),
                    "stop_line_type": "TRAFFIC_LIGHT", "ped_crossing_tokens": [], "traffic_light_tokens": [],
                    "road_block_token": ""})
        mb.arclines[lane_token[lid]] = arcline_pieces(shape)


def add_connectivity(mb: MapBuilder, net: Any, lanes: NetLanes, lane_token: dict[str, str]) -> None:
    """lane -> connector -> lane, from SUMO's connections (through up to 4 unexported internal lanes)."""

    def successors(lid: str, depth: int = 0) -> list[str]:
        out: list[str] = []
        for conn in net.getLane(lid).getOutgoing():
            nxt = conn.getViaLaneID() or conn.getToLane().getID()
            if nxt in lanes.poly:
                out.append(nxt)
            elif depth < 4 and nxt:
                try:
                    out += successors(nxt, depth + 1)
                except (KeyError, AttributeError):
                    continue
        return out

    incoming: dict[str, list[str]] = {lid: [] for lid in lanes.poly}
    outgoing: dict[str, list[str]] = {}
    for lid in sorted(lanes.poly):
        outgoing[lid] = sorted(set(successors(lid)))
        for o in outgoing[lid]:
            incoming[o].append(lid)
    for lid in sorted(lanes.poly):
        mb.connectivity[lane_token[lid]] = {
            "incoming": [lane_token[i] for i in sorted(set(incoming[lid]))],
            "outgoing": [lane_token[o] for o in outgoing[lid]],
        }


def add_walkable(
    mb: MapBuilder, rep: GeometryRepairs, lanes: NetLanes, segment_of_node: dict[str, str],
    bays: list[Polygon], swept: list[Polygon], swept_union: Any,
) -> None:
    """Crossings, walkways (less the parking bays and the swept regions) and the parking bays."""
    for eid, poly in lanes.crossing:
        node_id = eid[1:].rsplit("_c", 1)[0]
        mb.layers["ped_crossing"].append({"token": mb._tok("ped_crossing"), "polygon_token": mb.polygon(poly),
                                          "road_segment_token": segment_of_node.get(node_id, "")})
    not_walkable = rep.union([*bays, swept_union]) if bays or swept else Polygon()
    shapely.prepare(not_walkable)
    for poly in [*lanes.sidewalk_polys, *lanes.walk_polys]:
        cut = not not_walkable.is_empty and poly.intersects(not_walkable)
        for part in valid_polygons(rep.difference(poly, not_walkable)) if cut else [poly]:
            mb.layers["walkway"].append({"token": mb._tok("walkway"), "polygon_token": mb.polygon(part)})
    for poly in bays:
        mb.layers["carpark_area"].append({"token": mb._tok("carpark_area"), "polygon_token": mb.polygon(poly),
                                          "orientation": 0.0, "road_block_token": ""})


def export_map(
    net_file: Path,
    location: str,
    canvas_edge: tuple[float, float],
    tokens: TokenFactory,
    parking_bays: list[Polygon] | None = None,
    vehicle_lengths: dict[str, float] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Build the map-expansion JSON for one SUMO network.

    ``parking_bays`` (road-side bays cut into the sidewalk) become ``carpark_area`` records, are part of
    the drivable area and are removed from the walkways. ``vehicle_lengths`` (SUMO vClass -> the
    longest vehicle of that class) adds to the drivable area, and removes from the walkways, the
    region the box centres of those vehicles sweep through every turn (``swept_centres``): a bus's
    centre cuts a tight corner by up to ~2.5 m, across the kerb of SUMO's junction corners.

    :return: (map JSON, geometry summary with the drivable-area geometry under ``"drivable"``).
    """
    import sumolib

    net = sumolib.net.readNet(str(net_file), withInternal=True, withPedestrianConnections=True)
    mb = MapBuilder(tokens, location, canvas_edge)
    rep = GeometryRepairs()
    lanes = read_lanes(net, rep)
    walk_union = rep.union(lanes.walk_polys)
    swept = swept_by_vehicles(net, lanes, vehicle_lengths)
    swept_union = rep.union(swept)
    junctions = junction_polygons(net, rep, walk_union)
    bays = [p for b in (parking_bays or []) for p in valid_polygons(rep.valid(b))]
    drivable = add_drivable_area(mb, rep, [*lanes.poly.values(), *junctions.values(), *bays, *swept])
    segment_of_node = add_road_segments(mb, rep, lanes, junctions, drivable)
    lane_token = {lid: tokens.token("lane", location, lid) for lid in lanes.poly}
    add_lanes(mb, net, lanes, lane_token)
    add_connectivity(mb, net, lanes, lane_token)
    add_walkable(mb, rep, lanes, segment_of_node, bays, swept, swept_union)
    summary = {
        "drivable": rep.union(drivable),
        "counts": {k: len(v) for k, v in mb.layers.items()},
        "repairs": rep.as_dict(),
    }
    return mb.to_json(), summary


def render_prior(
    drivable: Any, canvas_edge: tuple[float, float], metres_per_pixel: float = 1.0
) -> np.ndarray:
    """Semantic-prior image (uint8 [H, W], 255 = drivable, row 0 = north edge) at ``metres_per_pixel``."""
    import cv2

    w = int(math.ceil(canvas_edge[0] / metres_per_pixel))
    h = int(math.ceil(canvas_edge[1] / metres_per_pixel))
    img = np.zeros((h, w), np.uint8)
    for poly in valid_polygons(drivable):
        ext = np.asarray(poly.exterior.coords) / metres_per_pixel
        ext[:, 1] = h - ext[:, 1]
        cv2.fillPoly(img, [ext.round().astype(np.int32)], 255)
        for ring in poly.interiors:
            hole = np.asarray(ring.coords) / metres_per_pixel
            hole[:, 1] = h - hole[:, 1]
            cv2.fillPoly(img, [hole.round().astype(np.int32)], 0)
    return img
