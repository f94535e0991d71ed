"""Planar geometry of the map export: SUMO shapes made valid on the millimetre grid, lane strips,
straight ``LSR`` arcline pieces, junction routes and the regions long vehicles' centres sweep."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.ops import unary_union

GRID = 0.001  # coordinates are written in millimetres


def round_mm(v: float) -> float:
    return round(float(v), 3)


def valid_polygons(geom: Any) -> list[Polygon]:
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


def largest_polygon(geom: Any) -> Polygon | None:
    parts = valid_polygons(geom)
    return max(parts, key=lambda p: p.area) if parts else None


def lane_strip(shape: list[tuple[float, float]], width: float) -> Polygon | None:
    pts = dedupe(shape)
    if len(pts) < 2:
        return None
    return largest_polygon(
        LineString(pts).buffer(width / 2.0, cap_style="flat", join_style="mitre", mitre_limit=2.5)
    )


def dedupe(shape: list[tuple[float, float]], tol: float = 0.01) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    for x, y in shape:
        if not out or math.hypot(x - out[-1][0], y - out[-1][1]) > tol:
            out.append((float(x), float(y)))
    return out


def arcline_pieces(shape: list[tuple[float, float]]) -> list[dict[str, Any]]:
    """A polyline as straight ``LSR`` arcline pieces (one per segment longer than 1 cm)."""
    pieces = []
    pts = dedupe(shape)
    for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:], strict=True):
        length = math.hypot(x1 - x0, y1 - y0)
        yaw = math.atan2(y1 - y0, x1 - x0)
        pieces.append(
            {
                "start_pose": [round_mm(x0), round_mm(y0), round(yaw, 6)],
                "end_pose": [round_mm(x1), round_mm(y1), round(yaw, 6)],
                "shape": "LSR",
                "radius": 999.999,
                "segment_length": [0.0, round_mm(length), 0.0],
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
    line = LineString(dedupe(path))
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
    return valid_polygons(shapely.make_valid(Polygon(ring)))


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
            first = LineString(dedupe(net.getLane(ids[0]).getShape()))
            last = LineString(dedupe(net.getLane(ids[-1]).getShape()))
            pts = list(substring(first, max(0.0, first.length - reach), first.length).coords)
            for mid_id in ids[1:-1]:
                pts += [tuple(p) for p in net.getLane(mid_id).getShape()]
            pts += list(substring(last, 0.0, min(reach, last.length)).coords)
            out.append((ids, [(float(x), float(y)) for x, y in pts]))
    return out


def cross_line(shape: list[tuple[float, float]], width: float, at_end: bool) -> list[tuple[float, float]]:
    pts = dedupe(shape)
    (x0, y0), (x1, y1) = (pts[-2], pts[-1]) if at_end else (pts[0], pts[1])
    px, py = (x1, y1) if at_end else (x0, y0)
    d = math.hypot(x1 - x0, y1 - y0) or 1.0
    nx, ny = -(y1 - y0) / d * width / 2.0, (x1 - x0) / d * width / 2.0
    return [(px + nx, py + ny), (px - nx, py - ny)]
