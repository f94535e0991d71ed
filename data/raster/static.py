"""The static layers (drivable, ped_crossing, walkway): ``StaticLayerRasterizer``'s ``get_map_mask``."""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np

from data.raster.config import STATIC_COLORS
from data.raster.geometry import clip_rings_to_square, ranges
from data.raster.map_tables import STATIC_ORDER, MapTables, PolygonLayer, WorldTables


class StaticLayers:
    """Static layers drawn per sample (mixed into ``LayerRasterizer``; reads ``_half``, ``_mask_scale``,
    ``_col0``, ``_mask_row0``, ``_H``)."""

    def _static_layers(
        self,
        tables: MapTables | WorldTables,
        poses: np.ndarray,
        names: tuple[str, ...],
        dst: dict[str, list[np.ndarray]],
        maps: np.ndarray | None = None,
    ) -> None:
        """``StaticLayerRasterizer``: ``get_map_mask`` of each of ``names`` (static layer names) for every
        agent pose [B, 3] (x, y, yaw) on this map, row-flipped, cropped, coloured. All three layers' polygons
        of all samples are culled, transformed and clipped together (one pass of array work), then filled
        sample by sample, layer by layer, in record order, in the layer's colour straight into the output
        (a mask set to 255 or 0 and coloured is the same image) at row-flipped coordinates.

        :param dst: per name, the (H, W, 3) uint8 image of each pose to write.
        :param maps: with world tables, the [B] map index of each pose.
        """
        B = len(poses)
        images = [[dst[n][k] if n in names else None for n in STATIC_ORDER] for k in range(B)]
        self._fill_static(tables, poses, names, images, maps)

    def _fill_static(
        self,
        tables: MapTables | WorldTables,
        poses: np.ndarray,
        names: tuple[str, ...],
        images: list[list[np.ndarray | None]],
        maps: np.ndarray | None = None,
    ) -> None:
        """Cull the static polygons of ``names`` for every pose and fill them into ``images[k][layer]``
        ((H, W, 3) uint8, every pixel written)."""
        B = len(poses)
        fused = tables.static
        which = cand = np.zeros(0, np.int64)
        if len(fused.bbox) and B:
            reach = self._half * math.sqrt(2.0) + 1.0
            bb = fused.bbox
            x, y = poses[:, 0:1], poses[:, 1:2]
            hit = (
                (bb[None, :, 0] <= x + reach)
                & (bb[None, :, 2] >= x - reach)
                & (bb[None, :, 1] <= y + reach)
                & (bb[None, :, 3] >= y - reach)
            )
            if len(names) < len(STATIC_ORDER):
                hit &= np.isin(tables.static_layer, [STATIC_ORDER.index(n) for n in names])[None]
            if maps is not None and isinstance(tables, WorldTables):  # each pose's own map only
                hit &= tables.static_map[None, :] == np.asarray(maps)[:, None]
            which, cand = np.nonzero(hit)  # sample-major, record order within a sample
        if cand.size:
            self._fill_polygons(images, fused, tables.static_layer[cand], which, cand, poses)
        for k in sorted(set(range(B)) - set(which.tolist())):  # nothing to draw
            for img in images[k]:
                if img is not None:
                    img.fill(0)

    def _fill_polygons(
        self,
        images: list[list[np.ndarray | None]],
        layer: PolygonLayer,
        layer_of: np.ndarray,
        which: np.ndarray,
        cand: np.ndarray,
        poses: np.ndarray,
    ) -> None:
        """Fill polygon ``cand[i]`` of ``layer`` (its layer's colour inside, holes 0) into
        ``images[which[i]][layer_of[i]]`` in the patch frame of ``get_map_mask`` for pose
        ``poses[which[i]]``: rotated by the devkit's patch angle, clipped to the patch, rounded to pixels,
        row-flipped. ``which`` is sorted: each sample's images are zeroed before its first polygon."""
        coef = patch_rotations(poses)
        counts = layer.poly_count[cand]
        ring_ids = ranges(layer.poly_first[cand], counts)
        pair = np.repeat(np.arange(len(cand)), counts)  # the (sample, polygon) pair of every ring
        # holes whose box misses the patch's reach square clip away to nothing: skip them before the work
        reach = self._half * math.sqrt(2.0) + 1.0
        bb = layer.ring_bbox[ring_ids]
        c = coef[which[pair]]
        near = (
            (bb[:, 0] <= c[:, 4] + reach)
            & (bb[:, 2] >= c[:, 4] - reach)
            & (bb[:, 1] <= c[:, 5] + reach)
            & (bb[:, 3] >= c[:, 5] - reach)
        )
        near |= ring_ids == layer.poly_first[layer.ring_poly[ring_ids]]  # exteriors always stay
        ring_ids, pair, c = ring_ids[near], pair[near], c[near]
        n_rings_of = np.bincount(pair, minlength=len(cand))
        pts, lens, clipped = self._ring_pixels(layer, ring_ids, c)
        offs = np.concatenate([[0], np.cumsum(lens)]).tolist()
        r, current = 0, -1
        for n_rings, k, lay in zip(n_rings_of.tolist(), which.tolist(), layer_of.tolist(), strict=True):
            if k != current:  # a new sample: zero its images before its first polygon
                current = k
                for img in images[k]:
                    if img is not None:
                        img.fill(0)
            canvas = images[k][lay]
            assert canvas is not None
            r0, r = r, r + n_rings
            _fill_polygon(canvas, STATIC_COLORS[STATIC_ORDER[lay]], pts, offs, clipped, r0, r)

    def _ring_pixels(
        self, layer: PolygonLayer, ring_ids: np.ndarray, c: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rings ``ring_ids`` rotated by their pose's ``c`` (``patch_rotations``), clipped to the patch,
        as int32 pixels (col, row) at flipped rows; returns them, each ring's length, and which were cut."""
        lens = layer.ring_len[ring_ids]
        idx = ranges(layer.ring_start[ring_ids], lens)
        v = layer.verts[idx]
        c = np.repeat(c, lens, axis=0)
        cosp, sinp = c[:, 0], c[:, 1]
        g = np.empty_like(v)
        g[:, 0] = (cosp * v[:, 0] + (-sinp) * v[:, 1] + c[:, 2]) - c[:, 4]
        g[:, 1] = (sinp * v[:, 0] + cosp * v[:, 1] + c[:, 3]) - c[:, 5]
        clipped = np.zeros(len(lens), bool)
        outside = np.abs(g) > self._half
        if outside.any():  # the devkit clips to the patch before rounding to pixels
            clipped = np.logical_or.reduceat(outside.any(1), np.cumsum(lens) - lens)
            g, lens = clip_rings_to_square(g, lens, self._half)
        px = (g[:, 0] + self._half) * self._mask_scale - self._col0
        py = (g[:, 1] + self._half) * self._mask_scale - self._mask_row0
        pts = np.round(np.stack([px, py], -1)).astype(np.int32)
        # get_map_mask's rows grow northwards and the devkit flips them: draw at the flipped rows (a pass
        # over every layer saved; the same pixels as flipping the drawn mask but for OpenCV's edge
        # tie-breaks, a few pixels in hundreds of samples by a one-off check on the embedded worlds)
        pts[:, 1] = (self._H - 1) - pts[:, 1]
        return pts, lens, clipped


def patch_rotations(poses: np.ndarray) -> np.ndarray:
    """[B, 6] per pose (x, y, yaw): the devkit's patch angle ``angle_of_rotation(correct_yaw(yaw))`` as
    shapely's rotation about (x, y) by -patch_angle, with Python floats as ``shapely.affinity`` computes
    them: (cos, sin, x offset, y offset, x, y)."""
    coef = np.zeros((len(poses), 6))
    for k, (x, y, yaw) in enumerate(poses.tolist()):
        yc = -np.pi - yaw if yaw <= 0 else np.pi - yaw
        patch_angle = ((np.pi / 2) + np.sign(-yc) * np.abs(yc)) * 180 / np.pi
        ang = -patch_angle * math.pi / 180.0
        cosp, sinp = math.cos(ang), math.sin(ang)
        cosp = 0.0 if abs(cosp) < 2.5e-16 else cosp
        sinp = 0.0 if abs(sinp) < 2.5e-16 else sinp
        coef[k] = (cosp, sinp, x - x * cosp + y * sinp, y - x * sinp - y * cosp, x, y)
    return coef


def _fill_polygon(canvas: np.ndarray, color: Any, pts: np.ndarray, offs: list[int], clipped: np.ndarray,
                  r0: int, r: int) -> None:
    """Fill the polygon of rings ``r0:r`` (exterior first; ring q is ``pts[offs[q]:offs[q + 1]]``)."""
    if offs[r0 + 1] - offs[r0] < 3:  # exterior clipped away: nothing of this polygon in the patch
        return
    cv2.fillPoly(canvas, [pts[offs[r0] : offs[r0 + 1]]], color)
    if r - r0 == 1:
        return
    holes = [pts[offs[q] : offs[q + 1]] for q in range(r0 + 1, r) if offs[q + 1] - offs[q] >= 3]
    if holes:
        cv2.fillPoly(canvas, holes, 0)
        # a hole cut by the patch border becomes part of GEOS's exterior ring: its edge is filled
        cut = [pts[offs[q] : offs[q + 1]] for q in range(r0 + 1, r)
               if clipped[q] and offs[q + 1] - offs[q] >= 3]
        if cut:
            cv2.polylines(canvas, cut, True, color, thickness=1)
