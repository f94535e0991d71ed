"""The ``canvas`` engines: map layers pre-rendered per map in lazily drawn tiles, and cropped from them."""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np

from data.raster.geometry import lane_colors
from data.raster.map_tables import MapTables

STATIC_BITS: dict[str, int] = {"drivable": 1, "ped_crossing": 2, "walkway": 4}
_LANE_LEVELS = 255  # lane heading quantised to 255 levels (1.41 deg); code 0 = no lane
_SUBPIXEL_BITS = 4  # OpenCV drawing with 1/16 pixel vertex precision


def _lane_codes(yaw: np.ndarray) -> np.ndarray:
    """Quantised lane headings: [N] radians -> [N] uint8 codes in 1..255."""
    frac = np.mod(yaw, 2 * np.pi) / (2 * np.pi)
    return (1 + np.mod(np.round(frac * _LANE_LEVELS), _LANE_LEVELS)).astype(np.uint8)


def lane_color_table(agent_yaw: float) -> np.ndarray:
    """[256, 1, 3] uint8 lookup table from lane codes to the devkit's ``color_by_yaw`` RGB for this agent."""
    yaws = np.arange(_LANE_LEVELS) * (2 * np.pi / _LANE_LEVELS)
    table = np.zeros((256, 1, 3), np.uint8)
    table[1 : _LANE_LEVELS + 1, 0] = np.floor(lane_colors(agent_yaw, yaws)).astype(np.uint8)
    return table


def _colorize(codes: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(H, W) uint8 codes -> (H, W, 3) uint8 through a [256, 1, 3] table, one plane at a time (OpenCV's
    single-channel lookup is several times faster than its 3-channel one); equal planes are looked up once."""
    looked_up: dict[bytes, np.ndarray] = {}
    planes = []
    for c in range(3):
        col = np.ascontiguousarray(table[:, 0, c])
        key = col.tobytes()
        if key not in looked_up:
            looked_up[key] = cv2.LUT(codes, col)
        planes.append(looked_up[key])
    return cv2.merge(planes)


@dataclass
class _Tile:
    static: np.ndarray  # [T, T] uint8, bit 1 drivable, 2 ped_crossing, 4 walkway
    lane: np.ndarray  # [T, T] uint8 lane code (0 none), already grown by the devkit's bilinear fringe

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return self.static, self.lane


class MapCanvas:
    """One map's drivable / ped_crossing / walkway masks and lane headings on a global pixel grid.

    The grid has ``resolution / supersample`` metres per pixel and its origin at global (0, 0): grid pixel
    (row, col) is the point ``(col * res, -row * res)``. It is cut into ``tile`` x ``tile`` pixel tiles
    drawn on first use (a tile with nothing on it costs nothing). Drawing uses the devkit's primitives
    (``cv2.fillPoly`` of each polygon with its holes cleared, in record order; thick lines along every 1 m
    lane segment in the devkit's lane-then-connector order) at sub-pixel vertex precision; the lane channel
    holds the segment's quantised heading, not a colour, so one canvas serves every agent heading. The lane
    strokes are grown by half an output pixel where empty, the fringe the devkit's bilinear rotation adds
    (with ``supersample=1``: one pixel down/right, to be sampled at the ``floor`` of the source point).
    """

    def __init__(
        self, tables: MapTables, resolution: float, thickness: int, supersample: int = 2, tile: int = 2048
    ) -> None:
        self.name = tables.name
        self.supersample = int(supersample)
        self.res = float(resolution) / self.supersample  # metres per grid pixel
        # OpenCV draws thickness t as t + 2 rows; the devkit's t at 1x covers (t + 2) * supersample grid rows
        self.thickness = max(1, (int(thickness) + 2) * self.supersample - 3)
        self.tile = int(tile)
        self.layers = tables.layers
        lanes = tables.lanes
        keep = np.flatnonzero(lanes.length >= 2)
        self._lane_pts: list[np.ndarray] = []  # per lane: [n, 2] float global pixel (col, row)
        self._lane_runs: list[list[tuple[int, int, int]]] = []  # per lane: (first pose, end pose, code)
        boxes = []
        for k in keep.tolist():
            poses = lanes.poses[lanes.start[k] : lanes.start[k] + lanes.length[k]]
            pts = np.stack([poses[:, 0] / self.res, -poses[:, 1] / self.res], -1)
            codes = _lane_codes(poses[:, 2])
            n = len(poses)
            brk = np.ones(n - 1, bool)
            brk[1:] = codes[1:-1] != codes[:-2]
            starts = np.flatnonzero(brk)
            ends = np.append(starts[1:], n - 1)
            self._lane_pts.append(pts)
            self._lane_runs.append(
                [(int(a), int(b), int(codes[a])) for a, b in zip(starts, ends, strict=True)]
            )
            boxes.append([pts[:, 0].min(), pts[:, 1].min(), pts[:, 0].max(), pts[:, 1].max()])
        self._lane_bbox = np.asarray(boxes, np.float64).reshape(-1, 4)  # pixel cmin, rmin, cmax, rmax
        self._poly_bbox = {}
        for name, layer in self.layers.items():
            bb = layer.bbox / self.res
            self._poly_bbox[name] = np.stack([bb[:, 0], -bb[:, 3], bb[:, 2], -bb[:, 1]], -1).reshape(-1, 4)

    @property
    def tile_bytes(self) -> int:
        return 2 * self.tile * self.tile

    def render_tile(self, ti: int, tj: int) -> _Tile | None:
        """Draw tile (row ``ti``, column ``tj``); ``None`` when nothing of the map falls on it."""
        T = self.tile
        r0, c0 = ti * T, tj * T
        m = self.thickness + 3.0

        def hits(bb: np.ndarray, margin: float) -> np.ndarray:
            return np.flatnonzero(
                (bb[:, 0] <= c0 + T + margin)
                & (bb[:, 2] >= c0 - margin)
                & (bb[:, 1] <= r0 + T + margin)
                & (bb[:, 3] >= r0 - margin)
            )

        lane_cand = hits(self._lane_bbox, m) if len(self._lane_bbox) else np.zeros(0, np.int64)
        poly_cand = {n: hits(bb, 2.0) for n, bb in self._poly_bbox.items()}
        if not lane_cand.size and not any(c.size for c in poly_cand.values()):
            return None
        static = np.zeros((T, T), np.uint8)
        for name, cand in poly_cand.items():
            if cand.size:
                static |= self._polygon_tile(name, cand, r0, c0) & STATIC_BITS[name]
        lane = self._lane_tile(lane_cand, r0, c0)
        if not static.any() and not lane.any():
            return None
        return _Tile(static=static, lane=lane)

    def _polygon_tile(self, name: str, cand: np.ndarray, r0: int, c0: int) -> np.ndarray:
        """The (T, T) mask (255 inside) of polygons ``cand`` of layer ``name`` on the tile at (r0, c0)."""
        T, res, layer = self.tile, self.res, self.layers[name]
        scale = float(1 << _SUBPIXEL_BITS)
        canvas = np.zeros((T, T), np.uint8)
        for p in cand.tolist():
            first, count = layer.poly_rings[p]
            rings = []
            for r in range(first, first + count):
                v = layer.verts[layer.ring_start[r] : layer.ring_start[r] + layer.ring_len[r]]
                px = np.stack([v[:, 0] / res - c0, -v[:, 1] / res - r0], -1)
                rings.append(np.round(px * scale).astype(np.int32))
            if len(rings[0]) < 3:
                continue
            # cv2.fillPoly on integer vertices (the devkit) also sets the pixels its edges pass through:
            # the outline reproduces that at sub-pixel precision, for the exterior and for the holes
            cv2.fillPoly(canvas, rings[:1], 255, shift=_SUBPIXEL_BITS)
            cv2.polylines(canvas, rings[:1], True, 255, 1, shift=_SUBPIXEL_BITS)
            holes = [h for h in rings[1:] if len(h) >= 3]
            if holes:
                cv2.fillPoly(canvas, holes, 0, shift=_SUBPIXEL_BITS)
        return canvas

    def _lane_tile(self, lane_cand: np.ndarray, r0: int, c0: int) -> np.ndarray:
        """The (T, T) heading codes of lanes ``lane_cand`` on the tile at (r0, c0), with their fringe."""
        T = self.tile
        scale = float(1 << _SUBPIXEL_BITS)
        lane = np.zeros((T + 2, T + 2), np.uint8)  # a margin for the fringe
        off = np.array([c0 - 1, r0 - 1], np.float64)
        for k in lane_cand.tolist():
            pts = np.round((self._lane_pts[k] - off) * scale).astype(np.int32)
            for a, b, code in self._lane_runs[k]:
                cv2.polylines(
                    lane, [pts[a : b + 1]], False, code, thickness=self.thickness, shift=_SUBPIXEL_BITS
                )
        k = 2 * (self.supersample // 2) + 1 if self.supersample > 1 else 2
        grown = cv2.dilate(
            lane,
            np.ones((k, k), np.uint8),
            anchor=(-1, -1) if self.supersample > 1 else (0, 0),
            borderType=cv2.BORDER_CONSTANT,
        )
        return np.where(lane > 0, lane, grown)[1 : T + 1, 1 : T + 1].copy()


class CanvasCache:
    """Tiles of every map's canvas, least recently used evicted beyond ``max_bytes`` (per process)."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = int(max_bytes)
        self._tiles: OrderedDict[tuple[str, int, int], _Tile | None] = OrderedDict()
        self._bytes = 0
        self.rendered = 0

    @property
    def bytes(self) -> int:
        return self._bytes

    def get(self, canvas: MapCanvas, ti: int, tj: int) -> _Tile | None:
        key = (canvas.name, ti, tj)
        if key in self._tiles:
            self._tiles.move_to_end(key)
            return self._tiles[key]
        tile = canvas.render_tile(ti, tj)
        self.rendered += 1
        self._tiles[key] = tile
        if tile is not None:
            self._bytes += canvas.tile_bytes
            while self._bytes > self.max_bytes and len(self._tiles) > 1:
                _, old = self._tiles.popitem(last=False)
                if old is not None:
                    self._bytes -= old.static.nbytes + old.lane.nbytes
        return tile


class CanvasLayers:
    """Map layers cropped from a ``MapCanvas`` (mixed into ``LayerRasterizer``; reads ``config``, ``_H``,
    ``_W``, ``_P``, ``_lock``, ``_canvas_cache``, ``_static_luts``, ``_out_to_patch``)."""

    def _canvas_window(self, canvas: MapCanvas, out_to_grid: np.ndarray, which: int) -> np.ndarray:
        """Sample the canvas channel ``which`` (0 static bits, 1 lane codes) at the nearest grid pixel of
        ``out_to_grid`` (3 x 3, output (col, row) -> global grid (col, row)) for every output pixel.

        A window inside one tile is sampled straight from the tile's array; one over several tiles from a
        mosaic of the parts they hold (one copy, one warp); pixels mapping outside every drawn tile stay 0."""
        H, W = self._H, self._W
        T = canvas.tile
        corners = out_to_grid[:2] @ np.array([[-1, W, -1, W], [-1, -1, H, H], [1, 1, 1, 1]], np.float64)
        c0, r0 = np.floor(corners.min(axis=1)).astype(np.int64) - 1
        c1, r1 = np.ceil(corners.max(axis=1)).astype(np.int64) + 2
        ti0, ti1, tj0, tj1 = int(r0 // T), int((r1 - 1) // T), int(c0 // T), int((c1 - 1) // T)
        with self._lock:
            tiles = [
                (ti, tj, self._canvas_cache.get(canvas, ti, tj))
                for ti in range(ti0, ti1 + 1)
                for tj in range(tj0, tj1 + 1)
            ]
        tiles = [t for t in tiles if t[2] is not None]
        flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
        if len(tiles) == 1 and (ti0, tj0) == (ti1, tj1):
            ti, tj, tile = tiles[0]
            m = out_to_grid[:2].copy()
            m[0, 2] -= tj * T
            m[1, 2] -= ti * T
            return cv2.warpAffine(tile.arrays[which], m, (W, H), flags=flags, borderMode=cv2.BORDER_CONSTANT)
        if not tiles:
            return np.zeros((H, W), np.uint8)
        # several tiles: copy the parts of the window each holds into one mosaic, then warp once
        mosaic = np.zeros((r1 - r0, c1 - c0), np.uint8)
        for ti, tj, tile in tiles:
            tr0, tc0 = ti * T, tj * T
            a0, a1 = max(r0, tr0), min(r1, tr0 + T)
            b0, b1 = max(c0, tc0), min(c1, tc0 + T)
            if a1 > a0 and b1 > b0:
                mosaic[a0 - r0 : a1 - r0, b0 - c0 : b1 - c0] = tile.arrays[which][
                    a0 - tr0 : a1 - tr0, b0 - tc0 : b1 - tc0
                ]
        m = out_to_grid[:2].copy()
        m[0, 2] -= c0
        m[1, 2] -= r0
        return cv2.warpAffine(mosaic, m, (W, H), flags=flags, borderMode=cv2.BORDER_CONSTANT)

    def _canvas_layers(
        self,
        canvas: MapCanvas,
        x: float,
        y: float,
        yaw: float,
        rot: np.ndarray,
        static_names: tuple[str, ...],
    ) -> dict[str, np.ndarray]:
        """drivable / ped_crossing / walkway / lane cropped from the map's canvas (``engine="canvas"``).

        Static layers (``static_names``): each output pixel takes the grid pixel nearest to the point the
        devkit's ``get_map_mask`` samples there. Lanes: the devkit draws at ``int()``-truncated pixels of
        its agent-centred canvas and rotates that bilinearly; we take the fringe-grown lane code nearest to
        the same source point (half a pixel compensates the truncation), then colour the codes for this
        agent's heading with a 256-entry table. Returns ``{name: (H, W, 3) uint8}`` for those layers.
        """
        res = self.config.resolution
        # static: output -> patch metres -> global metres -> grid pixels
        yc = -np.pi - yaw if yaw <= 0 else np.pi - yaw
        theta = (np.pi / 2) + np.sign(-yc) * np.abs(yc)
        cs, sn = math.cos(theta), math.sin(theta)
        to_global = np.array([[cs, -sn, x], [sn, cs, y], [0, 0, 1]])
        ss = canvas.supersample
        to_grid = np.array([[ss / res, 0, 0], [0, -ss / res, 0], [0, 0, 1]])
        out: dict[str, np.ndarray] = {}
        if static_names:
            static = self._canvas_window(canvas, to_grid @ to_global @ self._out_to_patch, 0)
            for name in static_names:
                out[name] = _colorize(static, self._static_luts[name])
        # lanes: output -> devkit canvas pixels (inverse rotation) -> grid pixels, minus half a pixel
        inv = np.vstack([cv2.invertAffineTransform(rot), [0, 0, 1]])
        c = float(int(self._P / 2))
        if ss > 1:  # nearest grid pixel of the point; the grown fringe is centred
            shift = np.array(
                [[ss, 0, ss * (x / res - c + 0.5)], [0, ss, ss * (-y / res - c + 0.5)], [0, 0, 1]]
            )
        else:  # floor of the point: the fringe grows down/right
            shift = np.array([[1, 0, x / res - c], [0, 1, -y / res - c], [0, 0, 1]])
        codes = self._canvas_window(canvas, shift @ inv, 1)
        out["lane"] = _colorize(codes, lane_color_table(yaw))
        return out
