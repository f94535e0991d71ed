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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.ops import unary_union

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
GRID = 0.001  # coordinates are written in millimetres


def _r(v: float) -> float:
    return round(float(v), 3)


def _polygons(geom: Any) -> list[Polygon]:
    """Valid non-empty polygons of ``geom`` on the millimetre grid."""
    if geom is None or geom.is_empty:
        return []
    if not geom.is_valid:
        geom = shapely.make_valid(geom)
    geom = shapely.set_precision(geom, GRID)
    if isinstance(geom, Polygon):
        parts = [geom]
    elif hasattr(geom, "geoms"):
        parts = [g for g in geom.geoms if isinstance(g, Polygon)]
        parts += [p for g in geom.geoms if isinstance(g, MultiPolygon) for p in g.geoms]
    else:
        parts = []
    return [p for p in parts if not p.is_empty and p.area > 0.01 and p.is_valid]


@dataclass
class GeometryRepairs:
    """How often SUMO's shapes needed repairing before GEOS would take them (recorded in world.json)."""

    invalid_polygons: int = 0  # shapes (junctions, walking areas, bays) that were invalid and made valid
    topology_retries: int = 0  # set operations GEOS refused, redone on snapped, valid inputs

    def valid(self, geom: Any) -> Any:
        """``geom`` itself when valid, else ``shapely.make_valid(geom)`` (counted)."""
        if geom.is_empty or geom.is_valid:
            return geom
        self.invalid_polygons += 1
        return shapely.make_valid(geom)

    def _retry(self, op: Callable[..., Any], *geoms: Any) -> Any:
        try:
            return op(*geoms)
        except shapely.errors.GEOSException:
            self.topology_retries += 1
        fixed = [shapely.set_precision(shapely.make_valid(g), GRID) for g in geoms]
        try:
            return op(*fixed)
        except shapely.errors.GEOSException:  # last resort: a zero buffer rebuilds every ring from scratch
            return op(*(g.buffer(0) for g in fixed))

    def difference(self, a: Any, b: Any) -> Any:
        """``a - b``; never raises a GEOS topology error."""
        return self._retry(lambda x, y: x.difference(y), a, b)

    def union(self, geoms: list[Any]) -> Any:
        """Union of ``geoms`` (empty polygon for none); never raises a GEOS topology error."""
        if not geoms:
            return Polygon()
        return self._retry(lambda *gs: unary_union(list(gs)), *geoms)

    def as_dict(self) -> dict[str, int]:
        return {"invalid_polygons": self.invalid_polygons, "topology_retries": self.topology_retries}


def _largest(geom: Any) -> Polygon | None:
    parts = _polygons(geom)
    return max(parts, key=lambda p: p.area) if parts else None


def _strip(shape: list[tuple[float, float]], width: float) -> Polygon | None:
    pts = _dedupe(shape)
    if len(pts) < 2:
        return None
    return _largest(
        LineString(pts).buffer(width / 2.0, cap_style="flat", join_style="mitre", mitre_limit=2.5)
    )


def _dedupe(shape: list[tuple[float, float]], tol: float = 0.01) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for x, y in shape:
        if not out or math.hypot(x - out[-1][0], y - out[-1][1]) > tol:
            out.append((float(x), float(y)))
    return out


def arcline_pieces(shape: list[tuple[float, float]]) -> list[dict[str, Any]]:
    """A polyline as straight ``LSR`` arcline pieces (one per segment longer than 1 cm)."""
    pieces = []
    pts = _dedupe(shape)
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        yaw = math.atan2(y1 - y0, x1 - x0)
        pieces.append(
            {
                "start_pose": [_r(x0), _r(y0), round(yaw, 6)],
                "end_pose": [_r(x1), _r(y1), round(yaw, 6)],
                "shape": "LSR",
                "radius": 999.999,
                "segment_length": [0.0, _r(length), 0.0],
            }
        )
    return pieces


def swept_centres(path: list[tuple[float, float]], length: float, step: float = 0.5) -> list[Polygon]:
    """Where the box centre of a vehicle up to ``length`` long can be while its front follows ``path``.

    SUMO keeps a vehicle's front and back bumpers on its route (the back ``length`` behind along the
    lanes) and reports the heading from back to front; ``sumo_city.run_sumo`` puts the box centre half a
    length behind the front along that heading, i.e. halfway along the chord. In a turn that chord cuts
    the corner: a bus's centre passes up to ~2.5 m inside its lane's centreline. The region returned lies
    between the path and the locus of those chord midpoints, so it holds the centres of all shorter
    vehicles too. Empty for a path shorter than ``length`` or one that never turns.
    """
    line = LineString(_dedupe(path))
    total = line.length
    if total <= length:
        return []
    s = np.append(np.arange(length, total, step), total)
    front = shapely.get_coordinates(shapely.line_interpolate_point(line, s))
    back = shapely.get_coordinates(shapely.line_interpolate_point(line, s - length))
    mid = (front + back) / 2.0
    if float(np.max(shapely.distance(shapely.points(mid), line))) < 0.05:
        return []  # a straight path: every centre lies on the lane itself
    ring = np.concatenate([front, mid[::-1]])
    return _polygons(shapely.make_valid(Polygon(ring)))


def connection_paths(
    net: Any, lanes: set[str], reach: float
) -> list[tuple[list[str], list[tuple[float, float]]]]:
    """Every lane-to-lane route through a junction as (lane ids, polyline).

    The polyline runs from ``reach`` metres before the end of the incoming lane through the internal
    lanes to ``reach`` metres into the outgoing lane; only lanes in ``lanes`` are followed.
    """
    from shapely.ops import substring

    out = []
    for lid in sorted(lanes):
        lane = net.getLane(lid)
        if lane.getEdge().getFunction() == "internal":
            continue
        for conn in lane.getOutgoing():
            ids, via = [lid], conn.getViaLaneID()
            while via and via in lanes:
                ids.append(via)
                nxt = list(net.getLane(via).getOutgoing())
                via = nxt[0].getViaLaneID() if len(nxt) == 1 else ""
                if not via and len(nxt) == 1:
                    ids.append(nxt[0].getToLane().getID())
            if len(ids) == 1:
                ids.append(conn.getToLane().getID())
            if ids[-1] not in lanes or net.getLane(ids[-1]).getEdge().getFunction() == "internal":
                continue
            first = LineString(_dedupe(net.getLane(ids[0]).getShape()))
            last = LineString(_dedupe(net.getLane(ids[-1]).getShape()))
            pts = list(substring(first, max(0.0, first.length - reach), first.length).coords)
            for mid_id in ids[1:-1]:
                pts += [tuple(p) for p in net.getLane(mid_id).getShape()]
            pts += list(substring(last, 0.0, min(reach, last.length)).coords)
            out.append((ids, [(float(x), float(y)) for x, y in pts]))
    return out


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
            self.layers["node"].append({"token": t, "x": _r(x), "y": _r(y)})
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
            self.layers["node"].append({"token": n, "x": _r(x), "y": _r(y)})
            nodes.append(n)
        self.layers["line"].append({"token": t, "node_tokens": nodes})
        return t

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"version": "1.3", "canvas_edge": [self.canvas_edge[0], self.canvas_edge[1]]}
        out.update(self.layers)
        out["arcline_path_3"] = self.arclines
        out["connectivity"] = self.connectivity
        return out


def _cross_line(shape: list[tuple[float, float]], width: float, at_end: bool) -> list[tuple[float, float]]:
    pts = _dedupe(shape)
    (x0, y0), (x1, y1) = (pts[-2], pts[-1]) if at_end else (pts[0], pts[1])
    px, py = (x1, y1) if at_end else (x0, y0)
    d = math.hypot(x1 - x0, y1 - y0) or 1.0
    nx, ny = -(y1 - y0) / d * width / 2.0, (x1 - x0) / d * width / 2.0
    return [(px + nx, py + ny), (px - nx, py - ny)]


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
    edges = sorted(net.getEdges(withInternal=True), key=lambda e: e.getID())

    def is_vehicle_lane(lane: Any) -> bool:
        return lane.allows("passenger") or lane.allows("bus") or lane.allows("truck")

    lane_poly: dict[str, Polygon] = {}
    lane_shape: dict[str, list[tuple[float, float]]] = {}
    lane_width: dict[str, float] = {}
    lane_edge: dict[str, str] = {}
    internal: set[str] = set()
    walk_polys: list[Polygon] = []
    sidewalk_polys: list[Polygon] = []
    crossing: list[tuple[str, Polygon]] = []
    for edge in edges:
        fn = edge.getFunction()
        for lane in edge.getLanes():
            shape = [(float(x), float(y)) for x, y in lane.getShape()]
            if fn in ("", "internal") and is_vehicle_lane(lane):
                poly = _strip(shape, lane.getWidth())
                if poly is None or len(arcline_pieces(shape)) == 0:
                    continue
                lane_poly[lane.getID()] = poly
                lane_shape[lane.getID()] = shape
                lane_width[lane.getID()] = lane.getWidth()
                lane_edge[lane.getID()] = edge.getID()
                if fn == "internal":
                    internal.add(lane.getID())
            elif fn == "" and lane.allows("pedestrian"):
                poly = _strip(shape, lane.getWidth())
                if poly is not None:
                    sidewalk_polys.append(poly)
            elif fn == "crossing":
                poly = _strip(shape, lane.getWidth())
                if poly is not None:
                    crossing.append((edge.getID(), poly))
            elif fn == "walkingarea":
                pts = _dedupe(shape)
                poly = _largest(rep.valid(Polygon(pts))) if len(pts) >= 3 else _strip(shape, lane.getWidth())
                if poly is not None:
                    walk_polys.append(poly)

    walk_union = rep.union(walk_polys)
    swept: list[Polygon] = []
    if vehicle_lengths:
        reach = max(vehicle_lengths.values())

        def design_length(ids: list[str]) -> float:
            lanes = [net.getLane(i) for i in ids]
            return max(
                (n for vc, n in vehicle_lengths.items() if all(ln.allows(vc) for ln in lanes)), default=0.0
            )

        for ids, path in connection_paths(net, set(lane_poly), reach):
            swept += swept_centres(path, design_length(ids))
        for lid in sorted(set(lane_poly) - internal):  # curved roads (the spider's rings) too
            swept += swept_centres(lane_shape[lid], design_length([lid]))
    swept_union = rep.union(swept)
    junction_polys: dict[str, Polygon] = {}
    for node in sorted(net.getNodes(), key=lambda n: n.getID()):
        shape = _dedupe([(float(x), float(y)) for x, y in node.getShape()])
        touches_vehicles = any(
            is_vehicle_lane(ln) for e in node.getIncoming() + node.getOutgoing() for ln in e.getLanes()
        )
        if len(shape) < 3 or not touches_vehicles:
            continue
        poly = _largest(rep.difference(rep.valid(Polygon(shape)), walk_union))
        if poly is not None:
            junction_polys[node.getID()] = poly

    bays = [p for b in (parking_bays or []) for p in _polygons(rep.valid(b))]
    # Drivable area: lanes + connectors + junction interiors + parking bays, closed over sub-decimetre gaps,
    # with a 0.3 m gutter so long vehicles' box centres stay on it through tight turns.
    union = rep.union([*lane_poly.values(), *junction_polys.values(), *bays, *swept])
    union = union.buffer(0.45, join_style="mitre").buffer(-0.15, join_style="mitre").simplify(0.02)
    drivable_parts = sorted(_polygons(union), key=lambda p: (-p.area, p.bounds))
    drivable_tokens: list[str] = []
    for poly in drivable_parts:
        t = mb._tok("drivable_area")
        mb.layers["drivable_area"].append({"token": t, "polygon_tokens": [mb.polygon(poly)]})
        drivable_tokens.append(t)
    tree = shapely.STRtree(drivable_parts)

    def drivable_of(poly: Polygon) -> str:
        hits = tree.query(poly.representative_point(), predicate="intersects")
        return drivable_tokens[int(hits[0])] if len(hits) else ""

    # Road segments: one per road edge, one per junction.
    segment_of_node: dict[str, str] = {}
    by_edge: dict[str, list[Polygon]] = {}
    for lid, poly in lane_poly.items():
        if lid not in internal:
            by_edge.setdefault(lane_edge[lid], []).append(poly)
    for eid in sorted(by_edge):
        poly = _largest(rep.union(by_edge[eid]).buffer(0.05, join_style="mitre"))
        if poly is None:
            continue
        t = mb._tok("road_segment")
        mb.layers["road_segment"].append(
            {
                "token": t,
                "polygon_token": mb.polygon(poly),
                "is_intersection": False,
                "drivable_area_token": drivable_of(poly),
            }
        )
    for nid, poly in junction_polys.items():
        t = mb._tok("road_segment")
        mb.layers["road_segment"].append(
            {
                "token": t,
                "polygon_token": mb.polygon(poly),
                "is_intersection": True,
                "drivable_area_token": drivable_of(poly),
            }
        )
        segment_of_node[nid] = t

    # Lanes, connectors, arclines and connectivity.
    lane_token = {lid: tokens.token("lane", location, lid) for lid in lane_poly}
    tls_lanes = set()
    for tls in net.getTrafficLights():
        for conn in tls.getConnections():
            tls_lanes.add(conn[0].getID())
    for lid in sorted(lane_poly):
        shape = lane_shape[lid]
        poly_t = mb.polygon(lane_poly[lid])
        if lid in internal:
            mb.layers["lane_connector"].append({"token": lane_token[lid], "polygon_token": poly_t})
        else:
            w = lane_width[lid]
            mb.layers["lane"].append(
                {
                    "token": lane_token[lid],
                    "polygon_token": poly_t,
                    "lane_type": "CAR",
                    "from_edge_line_token": mb.line(_cross_line(shape, w, at_end=False)),
                    "to_edge_line_token": mb.line(_cross_line(shape, w, at_end=True)),
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                }
            )
            if lid in tls_lanes:
                end = _cross_line(shape, w, at_end=True)
                stop = _largest(LineString(end).buffer(0.3, cap_style="flat"))
                if stop is not None:
                    mb.layers["stop_line"].append(
                        {
                            "token": mb._tok("stop_line"),
                            "polygon_token": mb.polygon(stop),
                            "stop_line_type": "TRAFFIC_LIGHT",
                            "ped_crossing_tokens": [],
                            "traffic_light_tokens": [],
                            "road_block_token": "",
                        }
                    )
        mb.arclines[lane_token[lid]] = arcline_pieces(shape)

    def successors(lid: str, depth: int = 0) -> list[str]:
        out: list[str] = []
        for conn in net.getLane(lid).getOutgoing():
            nxt = conn.getViaLaneID() or conn.getToLane().getID()
            if nxt in lane_poly:
                out.append(nxt)
            elif depth < 4 and nxt:
                try:
                    out += successors(nxt, depth + 1)
                except (KeyError, AttributeError):
                    continue
        return out

    incoming: dict[str, list[str]] = {lid: [] for lid in lane_poly}
    outgoing: dict[str, list[str]] = {}
    for lid in sorted(lane_poly):
        outs = sorted(set(successors(lid)))
        outgoing[lid] = outs
        for o in outs:
            incoming[o].append(lid)
    for lid in sorted(lane_poly):
        mb.connectivity[lane_token[lid]] = {
            "incoming": [lane_token[i] for i in sorted(set(incoming[lid]))],
            "outgoing": [lane_token[o] for o in outgoing[lid]],
        }

    for eid, poly in crossing:
        node_id = eid[1:].rsplit("_c", 1)[0]
        mb.layers["ped_crossing"].append(
            {
                "token": mb._tok("ped_crossing"),
                "polygon_token": mb.polygon(poly),
                "road_segment_token": segment_of_node.get(node_id, ""),
            }
        )
    not_walkable = rep.union([*bays, swept_union]) if bays or swept else Polygon()
    shapely.prepare(not_walkable)
    for poly in [*sidewalk_polys, *walk_polys]:
        cut = not not_walkable.is_empty and poly.intersects(not_walkable)
        for part in _polygons(rep.difference(poly, not_walkable)) if cut else [poly]:
            mb.layers["walkway"].append({"token": mb._tok("walkway"), "polygon_token": mb.polygon(part)})
    for poly in bays:
        mb.layers["carpark_area"].append(
            {
                "token": mb._tok("carpark_area"),
                "polygon_token": mb.polygon(poly),
                "orientation": 0.0,
                "road_block_token": "",
            }
        )

    summary = {
        "drivable": rep.union(drivable_parts),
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
    for poly in _polygons(drivable):
        ext = np.asarray(poly.exterior.coords) / metres_per_pixel
        ext[:, 1] = h - ext[:, 1]
        cv2.fillPoly(img, [ext.round().astype(np.int32)], 255)
        for ring in poly.interiors:
            hole = np.asarray(ring.coords) / metres_per_pixel
            hole[:, 1] = h - hole[:, 1]
            cv2.fillPoly(img, [hole.round().astype(np.int32)], 0)
    return img
