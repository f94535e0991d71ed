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
                poly = lane_strip(shape, lane.getWidth())
                if poly is None or len(arcline_pieces(shape)) == 0:
                    continue
                lane_poly[lane.getID()] = poly
                lane_shape[lane.getID()] = shape
                lane_width[lane.getID()] = lane.getWidth()
                lane_edge[lane.getID()] = edge.getID()
                if fn == "internal":
                    internal.add(lane.getID())
            elif fn == "" and lane.allows("pedestrian"):
                poly = lane_strip(shape, lane.getWidth())
                if poly is not None:
                    sidewalk_polys.append(poly)
            elif fn == "crossing":
                poly = lane_strip(shape, lane.getWidth())
                if poly is not None:
                    crossing.append((edge.getID(), poly))
            elif fn == "walkingarea":
                pts = dedupe(shape)
                poly = (largest_polygon(rep.valid(Polygon(pts))) if len(pts) >= 3
                        else lane_strip(shape, lane.getWidth()))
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
        shape = dedupe([(float(x), float(y)) for x, y in node.getShape()])
        touches_vehicles = any(
            is_vehicle_lane(ln) for e in node.getIncoming() + node.getOutgoing() for ln in e.getLanes()
        )
        if len(shape) < 3 or not touches_vehicles:
            continue
        poly = largest_polygon(rep.difference(rep.valid(Polygon(shape)), walk_union))
        if poly is not None:
            junction_polys[node.getID()] = poly

    bays = [p for b in (parking_bays or []) for p in valid_polygons(rep.valid(b))]
    # Drivable area: lanes + connectors + junction interiors + parking bays, closed over sub-decimetre gaps,
    # with a 0.3 m gutter so long vehicles' box centres stay on it through tight turns.
    union = rep.union([*lane_poly.values(), *junction_polys.values(), *bays, *swept])
    union = union.buffer(0.45, join_style="mitre").buffer(-0.15, join_style="mitre").simplify(0.02)
    drivable_parts = sorted(valid_polygons(union), key=lambda p: (-p.area, p.bounds))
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
        poly = largest_polygon(rep.union(by_edge[eid]).buffer(0.05, join_style="mitre"))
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
                    "from_edge_line_token": mb.line(cross_line(shape, w, at_end=False)),
                    "to_edge_line_token": mb.line(cross_line(shape, w, at_end=True)),
                    "left_lane_divider_segments": [],
                    "right_lane_divider_segments": [],
                }
            )
            if lid in tls_lanes:
                end = cross_line(shape, w, at_end=True)
                stop = largest_polygon(LineString(end).buffer(0.3, cap_style="flat"))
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
        for part in valid_polygons(rep.difference(poly, not_walkable)) if cut else [poly]:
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
    for poly in valid_polygons(drivable):
        ext = np.asarray(poly.exterior.coords) / metres_per_pixel
        ext[:, 1] = h - ext[:, 1]
        cv2.fillPoly(img, [ext.round().astype(np.int32)], 255)
        for ring in poly.interiors:
            hole = np.asarray(ring.coords) / metres_per_pixel
            hole[:, 1] = h - hole[:, 1]
            cv2.fillPoly(img, [hole.round().astype(np.int32)], 0)
    return img
