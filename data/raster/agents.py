"""The agents layer: ``AgentBoxesWithFadedHistory`` (target red, others by category, faded history)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from data.raster.config import CATEGORY_COLORS, TARGET_COLOR
from data.raster.geometry import box_corners, fade, ranges
from data.raster.windows import AGENT_BLOCK, block_windows, cheaper_windows, clear_box


class AgentLayers:
    """Agent boxes drawn per sample (mixed into ``LayerRasterizer``; reads ``annotations``, ``config``,
    ``_P``, ``_H``, ``_W``, ``_scratch`` and the warps of ``Warping``)."""

    def _agent_layers(
        self, anns: np.ndarray, samples: np.ndarray, rots: np.ndarray, dst: list[np.ndarray]
    ) -> None:
        """``AgentBoxesWithFadedHistory`` cropped, for target annotations ``anns`` [B] in ``samples`` [B]:
        every agent of the sample (and its history), target red.

        Boxes are drawn as the devkit does (``cv2.fillPoly`` of truncated ``boxPoints`` on its square
        canvas, in track order, faded history first), but only those that reach the output crop, and only
        the output blocks they land in are rotated (bilinear): a box whose rotated corners stay more than
        two pixels outside the crop changes no output pixel.

        :param dst: per target, the (H, W, 3) uint8 image to write.
        """
        P, H, W, B = self._P, self._H, self._W, len(anns)
        cand, which, track_len = self._agent_candidates(anns, samples)
        corners = self._box_corners(anns, cand, which)
        keep, (r0, r1, c0, c1) = self._output_windows(corners, rots[which])
        colors = self._box_colors(anns, cand, which, track_len, keep)
        polys = corners.reshape(-1, 4, 1, 2)
        idx = np.flatnonzero(keep)
        windows = block_windows(
            np.stack([c0[idx], r0[idx], c1[idx] - 1, r1[idx] - 1], -1),
            H,
            W,
            AGENT_BLOCK,
            which=which[idx],
            count=B,
        )
        first = np.searchsorted(which[idx], np.arange(B + 1))
        windows = cheaper_windows(windows, np.stack([r0[idx], r1[idx], c0[idx], c1[idx]], -1), first)
        for k in range(B):
            mine = idx[first[k] : first[k + 1]]
            if not len(mine):
                dst[k].fill(0)
                continue
            canvas = self._scratch.get("canvas", (P, P, 3))
            try:
                for q, color in zip(mine.tolist(), colors[mine].tolist(), strict=True):
                    cv2.fillPoly(canvas, [polys[q]], color)
                self._warp_windows(canvas, rots[k], windows[k], dst[k])
            finally:
                lo = corners[mine].min(axis=(0, 1))  # fillPoly sets pixels inside the corners' box only
                hi = corners[mine].max(axis=(0, 1))
                clear_box(canvas, (int(lo[1]) - 1, int(hi[1]) + 2, int(lo[0]) - 1, int(hi[0]) + 2))

    def _agent_candidates(
        self, anns: np.ndarray, samples: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(annotation, target) pairs to draw: every annotation of each sample that can reach the canvas
        (half diagonal plus a generous box and history margin), each expanded to its track (oldest first,
        the annotation last); returns them with each track's length."""
        t = self.annotations
        seconds = self.config.seconds_of_history
        counts = t.count[samples]
        cand = ranges(t.start[samples], counts)
        which = np.repeat(np.arange(len(anns)), counts)
        reach = self._P * self.config.resolution / 2 * math.sqrt(2.0) + 20.0 + (seconds * 40.0)
        near = np.max(np.abs(t.xy[cand] - t.xy[anns[which]]), axis=1) <= reach
        cand, which = cand[near], which[near]
        track_len = np.ones(len(cand), np.int64)
        if seconds > 0 and len(cand):
            tracks = [np.asarray([*t.past(a, seconds)[::-1], a], np.int64) for a in cand.tolist()]
            track_len = np.array([len(tr) for tr in tracks], np.int64)
            cand, which = np.concatenate(tracks), np.repeat(which, track_len)
        return cand, which, track_len

    def _box_corners(self, anns: np.ndarray, cand: np.ndarray, which: np.ndarray) -> np.ndarray:
        """The [N, 4, 2] canvas corners of each box, truncated toward zero as ``np.intp(boxPoints)``."""
        t = self.annotations
        res = self.config.resolution
        center = t.xy[anns[which]]
        rows, cols = self._to_pixels(t.xy[cand], center[:, 0], center[:, 1], self._P / 2)
        wl = t.size_wl[cand] / res
        return box_corners(cols, rows, wl[:, 1], wl[:, 0], t.yaw[cand]).astype(np.intp)

    def _output_windows(
        self, corners: np.ndarray, rot: np.ndarray
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """The output window (r0, r1, c0, c1) of every box (its rotated corners, two pixels of bilinear
        margin, clipped to the crop) and whether it is non-empty."""
        cf = corners.astype(np.float64)
        out_xy = np.stack(
            [
                rot[:, None, 0, 0] * cf[..., 0] + rot[:, None, 0, 1] * cf[..., 1] + rot[:, None, 0, 2],
                rot[:, None, 1, 0] * cf[..., 0] + rot[:, None, 1, 1] * cf[..., 1] + rot[:, None, 1, 2],
            ],
            -1,
        )
        lo_xy = np.floor(out_xy.min(axis=1)).astype(np.int64) - 2
        hi_xy = np.ceil(out_xy.max(axis=1)).astype(np.int64) + 3
        c0, c1 = np.clip(lo_xy[:, 0], 0, self._W), np.clip(hi_xy[:, 0], 0, self._W)
        r0, r1 = np.clip(lo_xy[:, 1], 0, self._H), np.clip(hi_xy[:, 1], 0, self._H)
        return (c1 > c0) & (r1 > r0), (r0, r1, c0, c1)

    def _box_colors(self, anns: np.ndarray, cand: np.ndarray, which: np.ndarray, track_len: np.ndarray,
                    keep: np.ndarray) -> np.ndarray:
        """[N, 3] int colours: target red, others by category; faded along each track with history.
        ``ValueError`` for a drawn box whose category the devkit cannot colour."""
        t = self.annotations
        is_target = t.instance[cand] == t.instance[anns[which]]
        codes = t.category[cand]
        bad = keep & ~is_target & (codes < 0)
        if bad.any():
            name = t.category_names[int(cand[np.flatnonzero(bad)[0]])]
            raise ValueError(
                f"cannot colour category {name!r}: the devkit's agent colours need 'vehicle', 'object', "
                f"'human' or 'animal' in the category name"
            )
        base = np.asarray(CATEGORY_COLORS, np.float64)[np.maximum(codes, 0)]
        base[is_target] = TARGET_COLOR
        if self.config.seconds_of_history > 0:
            k = 0
            for num in track_len.tolist():
                if num > 1:
                    for i in range(num):
                        base[k + i] = fade(tuple(base[k + i]), i, num - 1)
                k += num
        return base.astype(np.int64)  # int(): truncation, as the devkit's tuple -> cv2 colour
