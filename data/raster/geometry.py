"""Devkit-equivalent small helpers, vectorised: yaws, lane colours, box corners, ring clipping, fading."""

from __future__ import annotations

import numpy as np

from data.raster.config import CAT_HUMAN, CAT_OBJECT, CAT_UNKNOWN, CAT_VEHICLE


def quaternion_yaw_wxyz(q: np.ndarray) -> np.ndarray:
    """Yaw of [..., 4] (w, x, y, z) quaternions as the devkit's ``quaternion_yaw`` (rotate +x, atan2)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))


def _angle_diff(x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
    """``nuscenes.eval.common.utils.angle_diff(x, y, 2 pi)``, vectorised."""
    period = 2 * np.pi
    diff = np.mod(np.asarray(x) - np.asarray(y) + period / 2, period) - period / 2
    return np.where(diff > np.pi, diff - 2 * np.pi, diff)


# color_by_yaw's hsv_to_rgb(h, 1, 1) per sextant i of the hue: channel = _HSV_A[i] + _HSV_B[i] * f, which
# evaluates to exactly colorsys's 1, 0, f or 1 - f
_HSV_A = np.array([[1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1], [1, 0, 1]], np.float64)
_HSV_B = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1], [0, -1, 0], [1, 0, 0], [0, 0, -1]], np.float64)


def lane_colors(agent_yaw: float | np.ndarray, lane_yaw: np.ndarray) -> np.ndarray:
    """``static_layers.color_by_yaw`` for many poses: [N] yaws (and one agent yaw, or [N]) -> [N, 3] float
    RGB in [0, 255]."""
    angle = (_angle_diff(agent_yaw, lane_yaw) + np.pi) * 180 / np.pi
    h = angle / 360
    i = (h * 6.0).astype(np.int64)
    f = h * 6.0 - i
    i = i % 6
    return (_HSV_A[i] + _HSV_B[i] * f[..., None]) * 255


def box_corners(
    cols: np.ndarray, rows: np.ndarray, lengths: np.ndarray, widths: np.ndarray, yaws: np.ndarray
) -> np.ndarray:
    """``cv2.boxPoints(((col, row), (length, width), -yaw deg))`` for many boxes, in float32 as OpenCV.

    :return: [N, 4, 2] float32 corners (x = column, y = row).
    """
    angle_deg = (-yaws * 180 / np.pi).astype(np.float32)
    angle = angle_deg.astype(np.float64) * np.pi / 180.0
    b = np.cos(angle).astype(np.float32) * np.float32(0.5)
    a = np.sin(angle).astype(np.float32) * np.float32(0.5)
    cx, cy = cols.astype(np.float32), rows.astype(np.float32)
    w, h = lengths.astype(np.float32), widths.astype(np.float32)  # RotatedRect size = (length, width)
    p0x = cx - a * h - b * w
    p0y = cy + b * h - a * w
    p1x = cx + a * h - b * w
    p1y = cy - b * h - a * w
    p2x, p2y = np.float32(2) * cx - p0x, np.float32(2) * cy - p0y
    p3x, p3y = np.float32(2) * cx - p1x, np.float32(2) * cy - p1y
    return np.stack(
        [
            np.stack([p0x, p0y], -1),
            np.stack([p1x, p1y], -1),
            np.stack([p2x, p2y], -1),
            np.stack([p3x, p3y], -1),
        ],
        axis=1,
    )


def clip_rings_to_square(pts: np.ndarray, lens: np.ndarray, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Sutherland-Hodgman clip of many closed rings to the square ``[-half, half]^2``, all rings at once.

    :param pts: [N, 2] ring vertices, ring after ring; :param lens: [R] vertices per ring.
    :return: the clipped vertices and the new ring lengths (0 where a ring lies outside).
    Pieces a concave ring splits into stay one ring joined along the square's border, which fills the same
    pixels inside the square as the separate pieces GEOS returns.
    """
    for axis, sign in ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
        if len(pts) == 0:
            break
        c = pts[:, axis] if sign > 0 else -pts[:, axis]
        inside = c <= half
        if inside.all():  # nothing beyond this side: the pass would keep every vertex
            continue
        n = len(pts)
        nxt = np.arange(1, n + 1)
        nz = lens > 0
        ends = (np.cumsum(lens) - 1)[nz]
        nxt[ends] = ends - lens[nz] + 1  # a ring's last vertex is followed by its first
        in_n = inside[nxt]
        cross = inside != in_n
        ci = np.flatnonzero(cross)
        cc, nc = c[ci], c[nxt[ci]]
        p0 = pts[ci]
        hit = p0 + ((half - cc) / (nc - cc))[:, None] * (pts[nxt[ci]] - p0)
        hit[:, axis] = sign * half
        cand = np.empty((n, 2, 2))  # per edge: [crossing, next vertex]
        cand[ci, 0] = hit
        cand[:, 1] = pts[nxt]
        pts = cand.reshape(-1, 2)[np.stack([cross, in_n], axis=1).reshape(-1)]
        rid = np.repeat(np.arange(len(lens)), lens)
        lens = np.bincount(rid, weights=cross.astype(np.int64) + in_n, minlength=len(lens)).astype(np.int64)
    return pts, lens


def fade(color: tuple[float, float, float], step: int, total: int) -> tuple[float, float, float]:
    """``agents.fade_color``."""
    import colorsys

    if step == total:
        return color
    h, s, v = colorsys.rgb_to_hsv(*color)
    increment = (float(v) / 255.0 - 0.4) / total
    return colorsys.hsv_to_rgb(float(h), float(s), (0.4 + step * increment) * 255.0)


def category_code(name: str) -> int:
    if "vehicle" in name:
        return CAT_VEHICLE
    if "object" in name:
        return CAT_OBJECT
    if "human" in name or "animal" in name:
        return CAT_HUMAN
    return CAT_UNKNOWN


def ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(f, f + c)`` for each pair, without a Python loop."""
    total = int(count.sum())
    offs = np.cumsum(count) - count
    return np.arange(total) - np.repeat(offs, count) + np.repeat(first, count)
