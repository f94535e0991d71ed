"""Windowed warps: the heading-up rotation of a drawn canvas computed only in the output blocks that
something was drawn into (``block_windows``), one window a box where that is cheaper."""

from __future__ import annotations

import cv2
import numpy as np

LANE_BLOCK = (32, 16)  # output block (rows, columns) of the lane layer's windowed rotation
AGENT_BLOCK = 32  # the same for the agents layer
# the fixed cost of one windowed warpAffine call (Python and OpenCV set-up) in pixels of 3-channel bilinear
# warping: what a window must save to be worth a call (by an ad-hoc timing on this project's 2-core VM,
# ~4 us a call and ~5 ns a pixel)
WARP_CALL_PX = 800


def block_windows(
    boxes: np.ndarray,
    H: int,
    W: int,
    block: int | tuple[int, int],
    *,
    which: np.ndarray,
    count: int,
    full_above: float = 0.75,
) -> list[list[tuple[int, int, int, int]] | None]:
    """For each of ``count`` (H, W) images: windows (r0, r1, c0, c1) that cover every block (``block``
    pixels square, or (rows, columns)) touched by one of its ``boxes`` (rows of [N, 4] col0, row0, col1,
    row1, inclusive, any float, whose image ``which`` [N] names), each block once: the marked blocks of each
    block row, run by run, and runs of the same columns in consecutive block rows merged into one window
    (a vertical lane is one tall window, not one a row). ``None`` for an image with more than
    ``full_above`` of its blocks marked (one window over everything is then cheaper)."""
    bh, bw = (block, block) if isinstance(block, int) else block
    marked = _marked_blocks(boxes, -(-H // bh), -(-W // bw), bh, bw, which, count)
    full = marked.mean(axis=(1, 2)) > full_above
    edge = np.zeros((count, marked.shape[1], marked.shape[2] + 2), np.int8)
    edge[:, :, 1:-1] = marked & ~full[:, None, None]
    d = np.diff(edge, axis=2)
    img, rows, starts = np.nonzero(d == 1)
    ends = np.nonzero(d == -1)[2]  # in the same order as the starts: the i-th end closes the i-th run
    # merge runs with the same image and columns in consecutive block rows
    order = np.lexsort((rows, ends, starts, img))
    img, rows, starts, ends = img[order], rows[order], starts[order], ends[order]
    cont = np.zeros(len(img), bool)
    cont[1:] = (img[1:] == img[:-1]) & (starts[1:] == starts[:-1]) & (ends[1:] == ends[:-1])
    cont[1:] &= rows[1:] == rows[:-1] + 1
    head = np.flatnonzero(~cont)
    last = np.append(head[1:], len(img))[: len(head)] - 1
    img, top, bottom, starts, ends = img[head], rows[head], rows[last], starts[head], ends[head]
    order = np.lexsort((starts, top, img))  # image by image, top to bottom, left to right
    img, top, bottom, starts, ends = img[order], top[order], bottom[order], starts[order], ends[order]
    windows = list(
        zip(
            (top * bh).tolist(),
            np.minimum((bottom + 1) * bh, H).tolist(),
            (starts * bw).tolist(),
            np.minimum(ends * bw, W).tolist(),
            strict=True,
        )
    )
    bounds = np.searchsorted(img, np.arange(count + 1)).tolist()
    return [None if full[k] else windows[bounds[k] : bounds[k + 1]] for k in range(count)]


def _marked_blocks(boxes: np.ndarray, nby: int, nbx: int, bh: int, bw: int, which: np.ndarray,
                   count: int) -> np.ndarray:
    """[count, nby, nbx] bool: the blocks each image's boxes touch, by a 2-D difference array per image
    (one rectangle per box), built with one bincount, summed up."""
    w, per = nbx + 1, (nby + 1) * (nbx + 1)
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    bx0 = np.clip(np.floor(b[:, 0] / bw).astype(np.int64), 0, nbx)
    by0 = np.clip(np.floor(b[:, 1] / bh).astype(np.int64), 0, nby)
    bx1 = np.clip(np.floor(b[:, 2] / bw).astype(np.int64) + 1, 0, nbx)
    by1 = np.clip(np.floor(b[:, 3] / bh).astype(np.int64) + 1, 0, nby)
    ok = (bx1 > bx0) & (by1 > by0)
    bx0, by0, bx1, by1, base = bx0[ok], by0[ok], bx1[ok], by1[ok], np.asarray(which)[ok] * per
    flat = np.concatenate(
        [base + by0 * w + bx0, base + by0 * w + bx1, base + by1 * w + bx0, base + by1 * w + bx1]
    )
    sign = np.repeat(np.array([1.0, -1.0, -1.0, 1.0]), len(bx0))
    diff = np.bincount(flat, weights=sign, minlength=count * per).reshape(count, nby + 1, w)
    return diff.cumsum(1).cumsum(2)[:, :nby, :nbx] > 0.5


def cheaper_windows(
    blocks: list[list[tuple[int, int, int, int]] | None], boxes: np.ndarray, first: np.ndarray
) -> list[list[tuple[int, int, int, int]] | None]:
    """Per image, the cheaper of two window sets for a windowed warp: its ``block_windows`` (``None``:
    the full image) or one window per box (``boxes`` [N, 4] r0, r1, c0, c1, clipped to the image; image
    k's are ``first[k]:first[k + 1]``): small scattered boxes (agents) cover far fewer pixels one by one.
    The cost of a set is its pixels plus ``WARP_CALL_PX`` a window (a call's fixed cost)."""
    area = (boxes[:, 1] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 2])
    csum = np.concatenate([[0], np.cumsum(area)])
    n = np.diff(first)
    box_cost = (csum[first[1:]] - csum[first[:-1]] + n * WARP_CALL_PX).tolist()
    out: list[list[tuple[int, int, int, int]] | None] = []
    for k, wins in enumerate(blocks):
        if wins is None:
            block_cost = float("inf")  # the full warp: H * W pixels, more than any box set worth using
        else:
            block_cost = sum((r1 - r0) * (c1 - c0) + WARP_CALL_PX for r0, r1, c0, c1 in wins)
        if box_cost[k] < block_cost:
            wins = [tuple(b) for b in boxes[first[k] : first[k + 1]].tolist()]
        out.append(wins)
    return out


def clear_box(canvas: np.ndarray, box: tuple[int, int, int, int]) -> None:
    """Zero rows ``r0:r1`` and columns ``c0:c1`` of ``canvas`` (clipped to it)."""
    r0, r1, c0, c1 = box
    canvas[max(r0, 0) : max(r1, 0), max(c0, 0) : max(c1, 0)] = 0


class Warping:
    """The rasterizer's rotations and warps (mixed into ``LayerRasterizer``; reads its geometry:
    ``config``, ``_P``, ``_H``, ``_W``, ``_row0``, ``_col0``)."""

    def _rotation(self, yaw: float) -> np.ndarray:
        """The devkit's heading-up rotation of the canvas, shifted so ``warpAffine`` writes only the crop."""
        deg = ((np.pi / 2) + np.sign(-yaw) * np.abs(yaw)) * 180 / np.pi
        m = cv2.getRotationMatrix2D((self._P / 2, self._P / 2), deg, 1)
        m[0, 2] -= self._col0
        m[1, 2] -= self._row0
        return m

    def _warp(self, canvas: np.ndarray, rot: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Rotate a canvas into the (H, W, C) output (into ``out`` if given), bilinear like the devkit's
        ``cv2.warpAffine``."""
        return cv2.warpAffine(
            canvas,
            rot,
            (self._W, self._H),
            dst=out,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )

    def _to_pixels(
        self, xy: np.ndarray, cx: float | np.ndarray, cy: float | np.ndarray, center: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``utils.convert_to_pixel_coords`` (int() truncation) for [N, 2] global points around the agent
        position(s) ``cx, cy`` (scalars, or [N] arrays: one per point)."""
        res = self.config.resolution
        rows = center + (-(xy[:, 1] - cy)) / res
        cols = center + (xy[:, 0] - cx) / res
        big = float(1 << 20)
        return np.clip(rows, -big, big).astype(np.int64), np.clip(cols, -big, big).astype(np.int64)

    def _warp_windows(
        self,
        canvas: np.ndarray,
        rot: np.ndarray,
        windows: list[tuple[int, int, int, int]] | None,
        dst: np.ndarray,
    ) -> None:
        """The bilinear rotation of ``canvas`` straight into ``dst`` (H, W, 3), computed only in ``windows``
        (``block_windows``; the rest reads only zeros and is set to 0), or everywhere if ``None``."""
        if windows is None:
            self._warp(canvas, rot, dst)
            return
        dst.fill(0)
        if not windows:
            return
        # each window's matrix is the rotation shifted to its corner; the border is constant, not
        # transparent: at the canvas edge the bilinear read blends with 0 as in the full warp
        win = np.asarray(windows, np.int64).reshape(-1, 4)
        mats = np.repeat(rot[None], len(win), axis=0)
        mats[:, 0, 2] -= win[:, 2]
        mats[:, 1, 2] -= win[:, 0]
        linear, constant, warp = cv2.INTER_LINEAR, cv2.BORDER_CONSTANT, cv2.warpAffine
        for m, (r0, r1, c0, c1) in zip(mats, windows, strict=True):
            warp(canvas, m, (c1 - c0, r1 - r0), dst[r0:r1, c0:c1], linear, constant, 0)
