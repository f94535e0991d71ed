"""Each map prepared once for fast rasterization: polygon layers with bounding boxes, lanes discretised
and bucketed in a grid, and several maps' tables concatenated (picklable, no devkit objects)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from data.raster.config import MAP_LAYER_OF
from data.raster.geometry import ranges


@dataclass
class PolygonLayer:
    """Polygons of one map layer: rings as slices of one vertex array, plus per-polygon bounding boxes."""

    verts: np.ndarray  # [V, 2] float64 global
    ring_start: np.ndarray  # [R] int64
    ring_len: np.ndarray  # [R] int64
    poly_rings: list[tuple[int, int]]  # per polygon: (first ring, number of rings); ring 0 = exterior
    bbox: np.ndarray  # [P, 4] xmin, ymin, xmax, ymax

    def __post_init__(self) -> None:
        pr = np.asarray(self.poly_rings, np.int64).reshape(-1, 2)
        self.poly_first, self.poly_count = pr[:, 0].copy(), pr[:, 1].copy()
        # per ring: bounding box (to skip the holes far from a patch) and its polygon
        self.ring_bbox = np.zeros((len(self.ring_start), 4))
        if len(self.ring_start):
            for k, (col, fn) in enumerate(
                ((0, np.minimum), (1, np.minimum), (0, np.maximum), (1, np.maximum))
            ):
                self.ring_bbox[:, k] = fn.reduceat(self.verts[:, col], self.ring_start)
        self.ring_poly = np.repeat(np.arange(len(pr)), self.poly_count)


STATIC_ORDER: tuple[str, ...] = ("drivable", "ped_crossing", "walkway")
_LANE_CELL_M = 8.0  # side of the grid cells lane segments are bucketed in (metres)


def _fuse_layers(layers: list[PolygonLayer]) -> tuple[PolygonLayer, np.ndarray]:
    """Several polygon layers as one (their polygons one after another, each layer in its record order),
    and the [P] index of the layer each polygon came from: one sample's culling, transform and clipping
    then run once for all static layers."""
    verts, ring_start, ring_len, poly_rings, bbox, layer_of = [], [], [], [], [], []
    n_verts = n_rings = 0
    for k, layer in enumerate(layers):
        verts.append(layer.verts)
        ring_start.append(layer.ring_start + n_verts)
        ring_len.append(layer.ring_len)
        poly_rings += [(first + n_rings, count) for first, count in layer.poly_rings]
        bbox.append(layer.bbox)
        layer_of.append(np.full(len(layer.bbox), k, np.int64))
        n_verts += len(layer.verts)
        n_rings += len(layer.ring_start)
    fused = PolygonLayer(
        verts=np.concatenate(verts).reshape(-1, 2),
        ring_start=np.concatenate(ring_start).astype(np.int64),
        ring_len=np.concatenate(ring_len).astype(np.int64),
        poly_rings=poly_rings,
        bbox=np.concatenate(bbox).reshape(-1, 4),
    )
    return fused, np.concatenate(layer_of)


@dataclass
class LaneLayer:
    """Lanes then lane connectors (devkit order): polygons for selection, discretised poses for drawing."""

    polygons: np.ndarray  # [L] shapely Polygons (object array)
    bbox: np.ndarray  # [L, 4]
    poses: np.ndarray  # [N, 3] (x, y, yaw) of every lane, concatenated
    start: np.ndarray  # [L] int64 first pose of each lane
    length: np.ndarray  # [L] int64 number of poses of each lane

    def __post_init__(self) -> None:
        # segments (every pose but a lane's last starts one), bucketed by the cell of their first pose
        drawn = self.length >= 2
        seg = ranges(self.start[drawn], self.length[drawn] - 1)
        self.pose_lane = np.repeat(np.arange(len(self.length)), self.length)
        # does each pose lie on its lane's polygon (boundary included)? Then a square holding the pose meets
        # the polygon, and the lane selection needs no GEOS call for it
        if len(self.poses):
            import shapely

            self.pose_on_lane = shapely.intersects_xy(
                self.polygons[self.pose_lane], self.poses[:, 0], self.poses[:, 1]
            ).astype(bool)
        else:
            self.pose_on_lane = np.zeros(0, bool)
        steps = np.linalg.norm(self.poses[seg + 1, :2] - self.poses[seg, :2], axis=1)
        self.max_step = float(steps.max()) if len(steps) else 0.0  # longest segment, metres
        ij = np.floor(self.poses[seg, :2] / _LANE_CELL_M).astype(np.int64).reshape(-1, 2)
        cell0 = ij.min(0) if len(ij) else np.zeros(2, np.int64)
        ij -= cell0
        cells = (ij.max(0) + 1) if len(ij) else np.zeros(2, np.int64)
        key = ij[:, 0] * cells[1] + ij[:, 1]
        order = np.argsort(key, kind="stable")
        self._seg_by_cell, self._cell_key = seg[order], key[order]
        # the grid of each map (one here; several in a concatenation): origin cell, cells, first key
        self._cell0, self._cells = cell0.reshape(1, 2), cells.reshape(1, 2)
        self._key_base = np.zeros(1, np.int64)

    @classmethod
    def concat(cls, layers: list[LaneLayer]) -> LaneLayer:
        """The lanes of several maps as one layer (indices shifted, each map's grid kept: map ``m`` is
        ``layers[m]``, named by ``segments_near(maps=...)``), without recomputing anything."""
        out = cls.__new__(cls)
        poses = np.cumsum([0] + [len(lay.poses) for lay in layers])
        lanes = np.cumsum([0] + [len(lay.length) for lay in layers])
        spans = [int(lay._key_base[-1] + np.prod(lay._cells[-1])) for lay in layers]
        keys = np.cumsum([0] + spans)
        polygons = np.empty(int(lanes[-1]), dtype=object)
        polygons[:] = [p for lay in layers for p in lay.polygons]
        out.polygons = polygons
        out.bbox = np.concatenate([lay.bbox for lay in layers]).reshape(-1, 4)
        out.poses = np.concatenate([lay.poses for lay in layers]).reshape(-1, 3)
        out.start = np.concatenate([lay.start + poses[m] for m, lay in enumerate(layers)]).astype(np.int64)
        out.length = np.concatenate([lay.length for lay in layers]).astype(np.int64)
        out.pose_lane = np.concatenate([lay.pose_lane + lanes[m] for m, lay in enumerate(layers)])
        out.pose_on_lane = np.concatenate([lay.pose_on_lane for lay in layers]).astype(bool)
        out.max_step = max([lay.max_step for lay in layers], default=0.0)
        out._seg_by_cell = np.concatenate([lay._seg_by_cell + poses[m] for m, lay in enumerate(layers)])
        out._cell_key = np.concatenate([lay._cell_key + keys[m] for m, lay in enumerate(layers)])
        out._cell0 = np.concatenate([lay._cell0 for lay in layers]).reshape(-1, 2)
        out._cells = np.concatenate([lay._cells for lay in layers]).reshape(-1, 2)
        out._key_base = np.concatenate([lay._key_base + keys[m] for m, lay in enumerate(layers)])
        return out

    def segments_near(
        self,
        xmin: np.ndarray,
        ymin: np.ndarray,
        xmax: np.ndarray,
        ymax: np.ndarray,
        maps: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """For each of B boxes ([B] arrays, global metres, on map ``maps[b]`` of a concatenation; None: the
        first): every segment whose first pose lies in a grid cell that meets the box.

        :return: ``(seg, box)``: the segments' first-pose indices and their box, sorted by box, then in
            devkit drawing order.
        """
        B = len(xmin)
        m = np.zeros(B, np.int64) if maps is None else np.asarray(maps, np.int64)
        cell0, cells = self._cell0[m], self._cells[m]
        lo = np.floor(np.stack([xmin, ymin], -1) / _LANE_CELL_M).astype(np.int64) - cell0
        hi = np.floor(np.stack([xmax, ymax], -1) / _LANE_CELL_M).astype(np.int64) - cell0
        lo, hi = np.maximum(lo, 0), np.minimum(hi, cells - 1)
        n_rows = np.where((hi >= lo).all(1), hi[:, 0] - lo[:, 0] + 1, 0)
        box_of_row = np.repeat(np.arange(B), n_rows)
        rows = ranges(lo[:, 0], n_rows) * cells[box_of_row, 1] + self._key_base[m][box_of_row]
        first = np.searchsorted(self._cell_key, rows + lo[box_of_row, 1], side="left")
        last = np.searchsorted(self._cell_key, rows + hi[box_of_row, 1], side="right")
        seg = self._seg_by_cell[ranges(first, last - first)]
        key = np.sort(np.repeat(box_of_row, last - first) * len(self.poses) + seg)
        return key % len(self.poses), key // len(self.poses)


@dataclass
class MapTables:
    """One map prepared for fast rasterization."""

    name: str
    layers: dict[str, PolygonLayer]
    lanes: LaneLayer

    def __post_init__(self) -> None:
        self.static, self.static_layer = _fuse_layers([self.layers[n] for n in STATIC_ORDER])

    @classmethod
    def from_map_api(cls, map_api: Any, discretization: float) -> MapTables:
        """Build from a devkit ``NuScenesMap`` (polygons via its ``extract_polygon``, lanes via
        ``discretize_lanes``, so the geometry is the devkit's)."""
        import shapely

        layers = {}
        for ours, theirs in MAP_LAYER_OF.items():
            verts, ring_start, ring_len, poly_rings, bbox = [], [], [], [], []
            n_verts = 0
            for rec in getattr(map_api, theirs):
                tokens = rec["polygon_tokens"] if theirs == "drivable_area" else [rec["polygon_token"]]
                for tok in tokens:
                    poly = map_api.extract_polygon(tok)
                    # the devkit skips invalid polygons except on drivable_area (where GEOS would raise)
                    if poly.is_empty or (theirs != "drivable_area" and not poly.is_valid):
                        continue
                    rings = [np.asarray(poly.exterior.coords, np.float64)]
                    rings += [np.asarray(r.coords, np.float64) for r in poly.interiors]
                    poly_rings.append((len(ring_start), len(rings)))
                    for r in rings:
                        ring_start.append(n_verts)
                        ring_len.append(len(r))
                        n_verts += len(r)
                        verts.append(r)
                    bbox.append(poly.bounds)
            layers[ours] = PolygonLayer(
                verts=np.concatenate(verts) if verts else np.zeros((0, 2)),
                ring_start=np.asarray(ring_start, np.int64),
                ring_len=np.asarray(ring_len, np.int64),
                poly_rings=poly_rings,
                bbox=np.asarray(bbox, np.float64).reshape(-1, 4),
            )
        lane_recs = list(map_api.lane) + list(map_api.lane_connector)
        polys = [map_api.extract_polygon(r["polygon_token"]) for r in lane_recs]
        tokens = [r["token"] for r in lane_recs]
        disc = map_api.discretize_lanes(tokens, discretization)
        poses = [np.asarray(disc[t], np.float64).reshape(-1, 3) for t in tokens]
        parr = np.empty(len(polys), dtype=object)
        parr[:] = polys
        bbox = shapely.bounds(parr).reshape(-1, 4) if len(polys) else np.zeros((0, 4))
        length = np.array([len(p) for p in poses], np.int64)
        start = np.concatenate([[0], np.cumsum(length)[:-1]]).astype(np.int64) if len(poses) else length
        flat = np.concatenate(poses) if poses else np.zeros((0, 3))
        return cls(name=map_api.map_name, layers=layers, lanes=LaneLayer(parr, bbox, flat, start, length))


@dataclass
class WorldTables:
    """Several prepared maps' tables concatenated, so the array work of a batch spanning several maps is one
    pass (a shuffled batch of 16 spans 3-4 maps): lanes with each map's grid, static polygons with the map
    each came from."""

    names: tuple[str, ...]  # map m is names[m]
    lanes: LaneLayer
    static: PolygonLayer
    static_layer: np.ndarray  # [P] index into STATIC_ORDER
    static_map: np.ndarray  # [P] map index

    @classmethod
    def of(cls, tables: list[MapTables]) -> WorldTables:
        static, static_map = _fuse_layers([t.static for t in tables])
        return cls(
            names=tuple(t.name for t in tables),
            lanes=LaneLayer.concat([t.lanes for t in tables]),
            static=static,
            static_layer=np.concatenate([t.static_layer for t in tables]).astype(np.int64),
            static_map=static_map,
        )
