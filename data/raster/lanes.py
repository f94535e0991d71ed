"""The lane layer: ``draw_lanes_in_agent_frame`` (lanes near the agent coloured by heading, rotated
heading-up), for a batch of agents at once."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from data.raster.geometry import lane_colors, ranges
from data.raster.map_tables import LaneLayer
from data.raster.windows import LANE_BLOCK, block_windows, clear_box


@dataclass
class _LaneRuns:
    """Lane polylines of a batch of agents (``LayerRasterizer._lane_runs``)."""

    pts: np.ndarray  # [U, 2] int32 canvas pixels (col, row) of the poses the runs pass through
    p0: np.ndarray  # [R] first pose (index into pts) of each run
    p1: np.ndarray  # [R] one past its last pose
    colors: np.ndarray  # [R, 3] int32 RGB
    first: np.ndarray  # [B + 1]: agent k's runs are first[k]:first[k + 1]
    boxes: np.ndarray  # [S, 4] output boxes of the drawn segments (empty without rotations)
    box_sample: np.ndarray  # [S] the agent each box belongs to

    def extent(self, k: int, margin: int) -> tuple[int, int, int, int]:
        """Canvas rows r0:r1 and columns c0:c1 holding every pixel agent ``k``'s runs can set (their poses'
        box, widened by ``margin``)."""
        lo, hi = int(self.first[k]), int(self.first[k + 1])
        if lo == hi:
            return 0, 0, 0, 0
        pts = self.pts[int(self.p0[lo]) : int(self.p1[hi - 1])]
        (c0, r0), (c1, r1) = pts.min(axis=0), pts.max(axis=0)
        return int(r0) - margin, int(r1) + margin + 1, int(c0) - margin, int(c1) + margin + 1

    def draw(self, canvas: np.ndarray, k: int, thickness: int) -> None:
        """Draw agent ``k``'s runs on its (P, P, 3) canvas, in order."""
        lo, hi = int(self.first[k]), int(self.first[k + 1])
        for p0, p1, color in zip(
            self.p0[lo:hi].tolist(), self.p1[lo:hi].tolist(), self.colors[lo:hi].tolist(), strict=True
        ):
            cv2.polylines(canvas, [self.pts[p0:p1]], False, color, thickness=thickness)


class LaneLayers:
    """Lanes drawn per sample (mixed into ``LayerRasterizer``; reads ``config``, ``_P``, ``_H``, ``_W``,
    ``_scratch`` and the warps of ``Warping``)."""

    def _lane_hits(
        self, lanes: LaneLayer, poses: np.ndarray, k: np.ndarray, lane: np.ndarray, pose: np.ndarray
    ) -> np.ndarray:
        """For pairs (pose ``k[i]``, lane ``lane[i]``): is the lane among those ``get_records_in_radius``
        returns (its polygon meets the ``lane_radius`` square), with at least one segment to draw?
        ``pose[i]`` is one of the lane's discretised poses (index into ``lanes.poses``)."""
        import shapely

        r = self.config.lane_radius
        bb = lanes.bbox[lane]
        x, y = poses[k, 0], poses[k, 1]
        x0, x1, y0, y1 = x - r, x + r, y - r, y + r  # the devkit's patch, as shapely.box gets it
        hit = (bb[:, 0] <= x1) & (bb[:, 2] >= x0) & (bb[:, 1] <= y1) & (bb[:, 3] >= y0)
        hit &= lanes.length[lane] >= 2
        # bbox inside the square, or a pose on the polygon inside it: the polygon meets the square;
        # otherwise ask GEOS, as the devkit does
        inside = (bb[:, 0] >= x0) & (bb[:, 2] <= x1) & (bb[:, 1] >= y0) & (bb[:, 3] <= y1)
        px, py = lanes.poses[pose, 0], lanes.poses[pose, 1]
        inside |= lanes.pose_on_lane[pose] & (px >= x0) & (px <= x1) & (py >= y0) & (py <= y1)
        ask = np.flatnonzero(hit & ~inside)
        if ask.size:
            patches = shapely.box(x0[ask], y0[ask], x1[ask], y1[ask])
            hit[ask] = shapely.intersects(lanes.polygons[lane[ask]], patches)
        return hit

    def _lane_layers(
        self,
        lanes: LaneLayer,
        poses: np.ndarray,
        rots: np.ndarray,
        dst: list[np.ndarray],
        maps: np.ndarray | None = None,
    ) -> None:
        """``draw_lanes_in_agent_frame`` cropped, for every pose [B, 3] on this map: lanes whose polygon
        meets the square, coloured by yaw, rotated heading-up (bilinear) in the output blocks they reach,
        written to ``dst[k]`` (H, W, 3) uint8.
        """
        H, W = self._H, self._W
        runs = self._lane_runs(lanes, None, poses, rots, maps)
        windows = block_windows(runs.boxes, H, W, LANE_BLOCK, which=runs.box_sample, count=len(poses))
        for k in range(len(poses)):
            if runs.first[k] == runs.first[k + 1]:
                dst[k].fill(0)
                continue
            canvas = self._scratch.get("canvas", (self._P, self._P, 3))
            try:
                runs.draw(canvas, k, self.config.lane_thickness)
                self._warp_windows(canvas, rots[k], windows[k], dst[k])
            finally:
                clear_box(canvas, runs.extent(k, self.config.lane_thickness + 2))

    def _lane_runs(
        self,
        lanes: LaneLayer,
        member: np.ndarray | None,
        poses: np.ndarray,
        rots: np.ndarray | None,
        maps: np.ndarray | None = None,
    ) -> _LaneRuns:
        """``draw_lanes_on_image``'s segments for each pose [B, 3], in devkit order, as polylines: consecutive
        segments of one lane with one colour form a run (the same pixels as separate ``cv2.line`` calls).
        The lanes are the devkit's selection (``member=None``) or ``member[k]`` [B, L] bool.

        With ``rots`` [B, 2, 3] (canvas -> output), segments that cannot reach the output crop are left
        out: a thick line with round caps marks pixels within ``thickness / 2 + 1`` of the segment, and the
        bilinear rotation reads one more pixel, so a segment whose bounding box stays a margin of
        ``thickness + 4`` pixels outside the crop changes no output pixel; the runs then carry each drawn
        segment's output box (everything it can change, for the block windows). Without ``rots`` every
        segment of the member lanes is drawn.
        """
        if rots is None:
            if member is None:
                raise ValueError("_lane_runs without rotations needs the member lanes")
            k, lane = np.nonzero(member)
            lens = lanes.length[lane]
            seg = ranges(lanes.start[lane], np.maximum(lens - 1, 0))
            which = np.repeat(k, np.maximum(lens - 1, 0))
        else:
            seg, which = self._segments_near_crop(lanes, poses, rots, maps)
            seg, which = self._selected_segments(lanes, member, poses, seg, which)
        return self._runs_of(lanes, poses, rots, which * len(lanes.poses) + seg, which)

    def _segments_near_crop(
        self, lanes: LaneLayer, poses: np.ndarray, rots: np.ndarray, maps: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(segment, pose) pairs of the segments near each pose's output crop [B, 2, 3]: its corners, the
        cull margin and 2 px of truncation, mapped to global metres, widened by the longest segment."""
        H, W = self._H, self._W
        center = float(int(self._P / 2))
        m = float(self.config.lane_thickness + 4)
        res = self.config.resolution
        corner = np.array(
            [[-m - 2, -m - 2], [W + m + 1, -m - 2], [-m - 2, H + m + 1], [W + m + 1, H + m + 1]]
        )
        # output -> canvas: the rotation's inverse is its transpose (no LAPACK, whose threads would spin)
        d = corner[None] - rots[:, None, :, 2]  # [B, 4, 2]
        can = np.stack(
            [
                rots[:, None, 0, 0] * d[..., 0] + rots[:, None, 1, 0] * d[..., 1],
                rots[:, None, 0, 1] * d[..., 0] + rots[:, None, 1, 1] * d[..., 1],
            ],
            -1,
        )
        gx = poses[:, None, 0] + (can[..., 0] - center) * res
        gy = poses[:, None, 1] - (can[..., 1] - center) * res
        pad = lanes.max_step + 1e-6
        seg, which = lanes.segments_near(
            gx.min(1) - pad, gy.min(1) - pad, gx.max(1) + pad, gy.max(1) + pad, maps
        )
        # the grid's cells overshoot the crop: keep the segments whose first pose (before truncation)
        # lies within the cull margin plus one segment and 2 px of the crop, in output pixels (first:
        # it is cheaper than the lane selection and leaves it fewer segments)
        rot = rots[which]
        pxy = lanes.poses[seg]
        cols = center + (pxy[:, 0] - poses[which, 0]) / res
        rows = center - (pxy[:, 1] - poses[which, 1]) / res
        ox = rot[:, 0, 0] * cols + rot[:, 0, 1] * rows + rot[:, 0, 2]
        oy = rot[:, 1, 0] * cols + rot[:, 1, 1] * rows + rot[:, 1, 2]
        lim = m + lanes.max_step / res + 2.0
        keep = (ox >= -lim) & (ox <= W - 1 + lim) & (oy >= -lim) & (oy <= H - 1 + lim)
        return seg[keep], which[keep]

    def _selected_segments(
        self, lanes: LaneLayer, member: np.ndarray | None, poses: np.ndarray, seg: np.ndarray,
        which: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The pairs whose lane is a member of the pose's lanes: ``member`` [B, L], or the devkit's lane
        selection, asked once per (pose, lane) pair (lanes run in order)."""
        lane = lanes.pose_lane[seg]
        if member is not None:
            keep = member[which, lane]
        else:
            new_pair = np.ones(len(seg), bool)
            new_pair[1:] = (which[1:] != which[:-1]) | (lane[1:] != lane[:-1])
            first = np.flatnonzero(new_pair)
            hits = self._lane_hits(lanes, poses, which[first], lane[first], seg[first])
            keep = np.repeat(hits, np.diff(np.append(first, len(seg))))
        return seg[keep], which[keep]

    def _runs_of(
        self, lanes: LaneLayer, poses: np.ndarray, rots: np.ndarray | None, key: np.ndarray, which: np.ndarray
    ) -> _LaneRuns:
        """The polylines of the segments ``key`` (pose * n_poses + segment, sorted: sample by sample,
        devkit order within a sample), culled to the output crop with ``rots``."""
        n_poses = len(lanes.poses)
        center = float(int(self._P / 2))
        # every segment's two poses, sorted and once each (key is sorted: a segment's end pose is the next
        # segment's start unless that one starts elsewhere); segment i runs from used pose a[i] to a[i] + 1
        end_new = np.ones(len(key), bool)
        end_new[:-1] = key[1:] != key[:-1] + 1
        used = np.stack([key, key + 1], 1).reshape(-1)[
            np.stack([np.ones_like(end_new), end_new], 1).reshape(-1)
        ]
        step = 1 + end_new.astype(np.int64)
        a = np.cumsum(step) - step
        used_k = used // n_poses
        xy = lanes.poses[used % n_poses]
        rows, cols = self._to_pixels(xy[:, :2], poses[used_k, 0], poses[used_k, 1], center)
        pts = np.stack([cols, rows], -1).astype(np.int32)
        boxes = np.zeros((0, 4))
        if rots is not None:
            valid, boxes = self._output_boxes(pts, rots[used_k], a)
            key, a, which = key[valid], a[valid], which[valid]
        colors = np.floor(lane_colors(poses[which, 2], xy[a, 2])).astype(np.int32)  # segment from pose a
        # a segment continues the previous one's polyline when it starts where that one ends, same colour
        cont = np.zeros(len(key), bool)
        cont[1:] = (key[1:] == key[:-1] + 1) & np.all(colors[1:] == colors[:-1], axis=1)
        run_start = np.flatnonzero(~cont)
        run_stop = a[np.append(run_start[1:], len(key)) - 1] + 2  # past the last run segment's end pose
        run_colors = colors[run_start]
        first = np.searchsorted(which[run_start], np.arange(len(poses) + 1))
        box_sample = which if rots is not None else which[:0]
        return _LaneRuns(pts, a[run_start], run_stop, run_colors, first, boxes, box_sample)

    def _output_boxes(
        self, pts: np.ndarray, rot: np.ndarray, a: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Which segments (from pose ``a[i]`` to ``a[i] + 1`` of ``pts`` [U, 2], rotated by ``rot`` [U, 2, 3])
        come within the cull margin of the output, and the output box [S, 4] each of those can change."""
        H, W = self._H, self._W
        m = float(self.config.lane_thickness + 4)
        p = pts.astype(np.float64)
        o = np.stack(
            [
                p[:, 0] * rot[:, 0, 0] + p[:, 1] * rot[:, 0, 1] + rot[:, 0, 2],
                p[:, 0] * rot[:, 1, 0] + p[:, 1] * rot[:, 1, 1] + rot[:, 1, 2],
            ],
            -1,
        )  # pose -> output (col, row)
        lo = np.minimum(o[a], o[a + 1])
        hi = np.maximum(o[a], o[a + 1])
        valid = (hi[:, 0] >= -m) & (lo[:, 0] <= W - 1 + m) & (hi[:, 1] >= -m) & (lo[:, 1] <= H - 1 + m)
        reach = self.config.lane_thickness / 2.0 + 3.0  # a thick line's pixels and the bilinear read by them
        return valid, np.concatenate([lo[valid] - reach, hi[valid] + reach], axis=1)
