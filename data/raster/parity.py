"""Parity with the devkit: its own rendering of each base layer, and the comparison with ours."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from data.raster.config import BASE_LAYERS, STATIC_COLORS, RasterConfig
from data.raster.rasterizer import LayerRasterizer


def devkit_base_layers(
    helper: Any, map_api: Any, instance: str, sample: str, config: RasterConfig | None = None
) -> dict[str, np.ndarray]:
    """The devkit's own rendering of each base layer (the reference for parity), (H, W, 3) uint8 each.

    ``drivable``/``ped_crossing``/``walkway``: ``StaticLayerRasterizer``'s ``get_map_mask`` crop, one layer
    at a time; ``lane``: ``draw_lanes_in_agent_frame`` cropped; ``agents``: ``AgentBoxesWithFadedHistory``.
    """
    from nuscenes.eval.common.utils import quaternion_yaw
    from nuscenes.prediction.helper import angle_of_rotation
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.static_layers import (
        change_color_of_binary_mask,
        correct_yaw,
        draw_lanes_in_agent_frame,
        get_patchbox,
    )
    from nuscenes.prediction.input_representation.utils import get_crops
    from pyquaternion import Quaternion

    c = config if config is not None else RasterConfig()
    ann = helper.get_sample_annotation(instance, sample)
    x, y = ann["translation"][:2]
    yaw = quaternion_yaw(Quaternion(ann["rotation"]))
    side = 2 * max(c.meters_ahead, c.meters_behind, c.meters_left, c.meters_right)
    side_px = int(side / c.resolution)
    angle = angle_of_rotation(correct_yaw(yaw)) * 180 / np.pi
    names = ["drivable_area", "ped_crossing", "walkway"]
    masks = map_api.get_map_mask(get_patchbox(x, y, side), angle, names, canvas_size=(side_px, side_px))
    rows, cols = get_crops(
        c.meters_ahead, c.meters_behind, c.meters_left, c.meters_right, c.resolution, side_px
    )
    out: dict[str, np.ndarray] = {}
    for ours, mask in zip(("drivable", "ped_crossing", "walkway"), masks, strict=True):
        img = change_color_of_binary_mask(np.repeat(mask[::-1, :, np.newaxis], 3, 2), STATIC_COLORS[ours])
        out[ours] = np.ascontiguousarray(img[rows, cols])
    lanes = draw_lanes_in_agent_frame(
        side_px,
        x,
        y,
        yaw,
        radius=c.lane_radius,
        image_resolution=c.resolution,
        discretization_resolution_meters=c.lane_discretization,
        map_api=map_api,
    )
    out["lane"] = np.ascontiguousarray(lanes[rows, cols])
    agents = AgentBoxesWithFadedHistory(
        helper,
        seconds_of_history=c.seconds_of_history,
        resolution=c.resolution,
        meters_ahead=c.meters_ahead,
        meters_behind=c.meters_behind,
        meters_left=c.meters_left,
        meters_right=c.meters_right,
    )
    out["agents"] = agents.make_representation(instance, sample)
    return {n: out[n] for n in BASE_LAYERS}


def hue_deg(rgb: np.ndarray) -> np.ndarray:
    """Hue in degrees of [N, 3] RGB values (any scale)."""
    rgb = rgb.astype(np.float64)
    r, g, b = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    mx, mn = rgb.max(1), rgb.min(1)
    d = np.where(mx - mn == 0, 1.0, mx - mn)
    h = np.where(mx == r, (g - b) / d % 6, np.where(mx == g, (b - r) / d + 2, (r - g) / d + 4))
    return h * 60.0


@dataclass
class _ParityTally:
    """Sums over the compared samples of ``parity_report``, layer by layer."""

    inter: dict[str, int] = field(default_factory=lambda: dict.fromkeys(BASE_LAYERS, 0))
    union: dict[str, int] = field(default_factory=lambda: dict.fromkeys(BASE_LAYERS, 0))
    same: dict[str, int] = field(default_factory=lambda: dict.fromkeys(BASE_LAYERS, 0))
    worst: dict[str, float | None] = field(default_factory=lambda: dict.fromkeys(BASE_LAYERS, None))
    measured: dict[str, int] = field(default_factory=lambda: dict.fromkeys(BASE_LAYERS, 0))  # drew a pixel
    hue_sum: float = 0.0
    hue_n: int = 0
    pixels: int = 0

    def add(self, ours: dict[str, np.ndarray], ref: dict[str, np.ndarray]) -> None:
        for name in BASE_LAYERS:
            a, b = ours[name], ref[name]
            ma, mb = a.any(-1), b.any(-1)
            i, u = int((ma & mb).sum()), int((ma | mb).sum())
            self.inter[name] += i
            self.union[name] += u
            self.same[name] += int((a == b).all(-1).sum())
            if u:
                self.measured[name] += 1
                worst = self.worst[name]
                self.worst[name] = i / u if worst is None else min(worst, i / u)
            if name == "lane" and (both := ma & mb).any():
                d = np.abs(hue_deg(a[both]) - hue_deg(b[both])) % 360
                self.hue_sum += float(np.minimum(d, 360 - d).sum())
                self.hue_n += int(both.sum())
        self.pixels += ours["drivable"].shape[0] * ours["drivable"].shape[1]

    def layers(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for name in BASE_LAYERS:
            out[name] = {
                "iou": self.inter[name] / self.union[name] if self.union[name] else None,
                "worst_sample_iou": self.worst[name],
                "identical_pixels": self.same[name] / self.pixels if self.pixels else None,
                "drawn_pixels": self.union[name],
                "measured_samples": self.measured[name],
            }
        out["lane"]["mean_hue_diff_deg"] = self.hue_sum / self.hue_n if self.hue_n else None
        out["lane"]["hue_pixels"] = self.hue_n
        return out


def parity_report(
    rasterizer: LayerRasterizer, helper: Any, tokens: list[str], *, progress: bool = False
) -> dict[str, Any]:
    """Compare our base layers with the devkit's on ``tokens`` (``"<instance>_<sample>"``).

    Per layer: pooled mask IoU (sum of intersections / sum of unions over samples; mask = any channel > 0),
    the worst per-sample IoU, and the fraction of pixels whose RGB values are identical. For ``lane`` also the
    mean circular hue difference (degrees) over pixels drawn in both. Samples where the devkit itself
    crashes (its known ``get_map_mask`` AttributeError) are counted and skipped.

    A figure that nothing measured is ``None``, never a perfect score: a layer's ``iou`` when neither
    rendering drew a pixel of it on any compared sample (``drawn_pixels`` 0, e.g. when the devkit failed on
    every sample), ``worst_sample_iou`` when no sample drew it, ``identical_pixels`` when no sample was
    compared, the lane hue difference when no pixel was drawn by both.

    :return: ``{"samples", "devkit_failures", "config", "layers": {name: {"iou", "worst_sample_iou",
        "identical_pixels", "drawn_pixels", "measured_samples"}}}`` (lane also ``mean_hue_diff_deg``,
        ``hue_pixels``).
    """
    from rich.progress import track

    from data.nuscenes_io import open_map

    maps: dict[str, Any] = {}
    tally = _ParityTally()
    done, failures = 0, []
    for tok in track(tokens, description="parity") if progress else tokens:
        inst, samp = tok.split("_")
        map_name = helper.get_map_name_from_sample_token(samp)
        if map_name not in maps:
            maps[map_name] = open_map(rasterizer.dataroot, map_name)
        try:
            ref = devkit_base_layers(helper, maps[map_name], inst, samp, rasterizer.config)
        except (AttributeError, ValueError) as exc:  # the devkit's own crashes on edge-touching polygons
            failures.append(f"{tok}: {type(exc).__name__}: {exc}")
            continue
        tally.add(rasterizer.base_layers(inst, samp), ref)
        done += 1
    return {
        "samples": done,
        "devkit_failures": failures,
        "config": rasterizer.config.to_dict(),
        "layers": tally.layers(),
    }


PARITY_GOALS: dict[str, float] = {
    "drivable": 0.98,
    "ped_crossing": 0.98,
    "walkway": 0.98,
    "lane": 0.90,
    "agents": 0.95,
}
"""Minimum pooled IoU per layer against the devkit (lane also: mean hue difference <= 10 degrees)."""
LANE_HUE_GOAL_DEG = 10.0


def parity_problems(report: dict[str, Any]) -> list[str]:
    """Why ``report`` (``data.raster.parity_report``) does not show the parity goals met: a goal missed, or
    a figure nothing measured (no sample compared, a layer drawn by neither rendering, no lane pixel drawn
    by both). Empty when every goal was measured and met."""
    problems = []
    if report["samples"] == 0:
        failed = report["devkit_failures"]
        why = f"the devkit failed on all {len(failed)} (first: {failed[0]})" if failed else "no samples given"
        return [f"no sample was compared ({why}): nothing was measured"]
    for name, goal in PARITY_GOALS.items():
        m = report["layers"][name]
        if m["iou"] is None:
            problems.append(
                f"{name}: not measured (neither rendering drew it on the {report['samples']} samples); "
                "compare more or other samples"
            )
        elif m["iou"] < goal:
            problems.append(f"{name}: IoU {m['iou']:.4f} is below the goal {goal:.2f}")
    lane = report["layers"]["lane"]
    hue = lane.get("mean_hue_diff_deg")
    if lane["iou"] is not None and hue is None:
        problems.append("lane: hue difference not measured (no pixel drawn by both); compare more samples")
    elif hue is not None and hue > LANE_HUE_GOAL_DEG:
        problems.append(f"lane: mean hue difference {hue:.2f} deg is above the goal {LANE_HUE_GOAL_DEG:g}")
    return problems
