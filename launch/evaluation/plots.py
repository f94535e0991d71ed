"""The figures of ``parallelnet visualize`` drawn over rasters: prediction grids (the paper's figure 7), the
layer inputs (figure 3), each branch's hypotheses beside the fused modes; the raster geometry they share
and ``save_figure`` (PNG, atomically). matplotlib with the Agg backend (no display needed)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data.atomic import atomic_path  # noqa: E402

PAPER_BRANCHES = ("drivable+lane", "lane+agents", "drivable", "agents")
MODE_COLOR = "#e6550d"  # predicted modes (alpha by probability)
GT_COLOR = "#111111"  # ground truth, white-outlined: distinct from every lane hue
AGENT_COLOR = "#d62728"


class VisualizeError(RuntimeError):
    """A picture cannot be drawn from the given inputs; the message says what to run first."""


def save_figure(fig: plt.Figure, path: Path, dpi: int = 110) -> Path:
    """Save a figure as PNG atomically (``data.atomic``); closes the figure."""
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)
    return Path(path)


# --------------------------------------------------------------------------------------------------
# Raster geometry: agent frame (devkit: heading +y, right +x) -> pixels (heading up)
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RasterGeometry:
    """Where the agent sits in the devkit's agent-centred raster (heading up) and the pixel size."""

    resolution: float  # metres per pixel
    agent_row: float  # pixel row of the agent's centre
    agent_col: float  # pixel column of the agent's centre
    shape: tuple[int, int]  # (H, W)

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Agent-frame metres [..., 2] (x right, y ahead) -> (column, row) pixel coordinates [..., 2]."""
        xy = np.asarray(xy, dtype=np.float64)
        col = self.agent_col + xy[..., 0] / self.resolution
        row = self.agent_row - xy[..., 1] / self.resolution
        return np.stack([col, row], axis=-1)


def geometry_of(raster_config: Any) -> RasterGeometry:
    """Geometry of a ``data.raster.RasterConfig``: the devkit renders a square of side
    ``2 * max(meters_*)`` centred on the agent and crops ``rows [0, ahead + behind)`` and
    ``cols [P/2 - left, P/2 + right)`` from it (``get_crops``)."""
    c = raster_config
    res = float(c.resolution)
    side_px = int(2 * max(c.meters_ahead, c.meters_behind, c.meters_left, c.meters_right) / res)
    row0 = 0
    col0 = int(side_px / 2 - c.meters_left / res)
    h = int((c.meters_ahead + c.meters_behind) / res)
    w = int(side_px / 2 + c.meters_right / res) - col0
    return RasterGeometry(res, side_px / 2 - row0, side_px / 2 - col0, (h, w))


def make_rasterizer(dataroot: str | Path, version: str, cfg: Any | None = None) -> Any:
    """``data.raster.LayerRasterizer`` at a run config's geometry (the devkit's when ``cfg`` is None)."""
    from data.raster import LayerRasterizer

    raster_cfg = cfg.raster.to_raster_config() if cfg is not None else None
    return LayerRasterizer(dataroot, version, raster_cfg)


def to_hwc(image: np.ndarray) -> np.ndarray:
    """[3, H, W] or [H, W, 3] uint8 -> [H, W, 3]."""
    image = np.asarray(image)
    return np.transpose(image, (1, 2, 0)) if image.shape[0] == 3 and image.shape[-1] != 3 else image


def raster_key() -> list[Any]:
    """Legend handles for what the dimmed drivable+lane raster shows: the drivable area, off-road, and
    the lane colours (the devkit's hue of a lane's heading relative to the agent's)."""
    from matplotlib.patches import Patch

    from data.raster.geometry import lane_colors

    headings = ((0.0, "same heading"), (np.pi / 2, "heading left"), (-np.pi / 2, "heading right"),
                (np.pi, "opposite"))
    rgb = lane_colors(0.0, np.array([h for h, _ in headings])) / 255
    dim = 0.55 * rgb + 0.45  # as drawn: under the white veil of the panels
    handles = [Patch(fc="white", ec="#999999", label="drivable area"),
               Patch(fc=(0.45, 0.45, 0.45), ec="#999999", label="off-road (no drivable area)")]
    handles += [Patch(fc=tuple(c), label=f"lane, {name}") for c, (_, name) in zip(dim, headings, strict=True)]
    return handles


def agents_key() -> list[Any]:
    """Legend handles for the ``agents`` layer's boxes (the devkit's colours, dimmed as drawn)."""
    from matplotlib.patches import Patch

    def dim(rgb: tuple[int, int, int]) -> tuple[float, ...]:
        return tuple(0.55 * c / 255 + 0.45 for c in rgb)

    return [Patch(fc=dim((255, 0, 0)), label="agents layer: the predicted agent"),
            Patch(fc=dim((255, 255, 0)), label="agents layer: other vehicles")]


def scale_bar(ax: Any, geometry: RasterGeometry, metres: float = 10.0) -> None:
    """A ``metres`` bar in the panel's lower left corner."""
    h, _ = geometry.shape
    length = metres / geometry.resolution
    x0, y0 = 0.05 * geometry.shape[1], 0.94 * h
    ax.plot([x0, x0 + length], [y0, y0], color="black", lw=2.5, solid_capstyle="butt")
    ax.text(x0 + length / 2, y0 - 0.02 * h, f"{metres:g} m", ha="center", va="bottom", fontsize=7)


def _agent_box(helper: Any, instance: str, sample: str) -> np.ndarray:
    """The agent's footprint corners in its own frame [4, 2] (x right, y ahead)."""
    ann = helper.get_sample_annotation(instance, sample)
    w, length = float(ann["size"][0]), float(ann["size"][1])
    return np.array([[-w / 2, -length / 2], [w / 2, -length / 2], [w / 2, length / 2], [-w / 2, length / 2]])


def _turn_angles(predictions: Sequence[dict[str, Any]], helper: Any) -> np.ndarray:
    """Signed angle (radians, + to the right) from the agent's heading to its ground truth's end point."""
    from nuscenes.prediction.helper import convert_global_coords_to_local

    out = np.zeros(len(predictions))
    for i, p in enumerate(predictions):
        gt = helper.get_future_for_agent(p["instance"], p["sample"], 6, in_agent_frame=False)
        if len(gt):
            ann = helper.get_sample_annotation(p["instance"], p["sample"])
            local = convert_global_coords_to_local(gt, ann["translation"], ann["rotation"])
            out[i] = math.atan2(local[-1, 0], max(local[-1, 1], 1e-3))
    return out


def _turning_ranking(predictions: Sequence[dict[str, Any]], helper: Any) -> list[int]:
    """Entries by how much their agent turns, alternating left and right turns, each scene once first:
    the turning panels show distinct situations, not one intersection four times."""
    angles = _turn_angles(predictions, helper)
    scene = [helper.data.get("sample", p["sample"])["scene_token"] for p in predictions]
    left = [int(i) for i in np.argsort(angles, kind="stable") if angles[i] < 0]
    right = [int(i) for i in np.argsort(-angles, kind="stable") if angles[i] > 0]
    interleaved = [i for pair in zip(left, right, strict=False) for i in pair]
    interleaved += left[len(right):] + right[len(left):]
    first: list[int] = []
    for i in interleaved:  # the first entry of each scene
        if all(scene[j] != scene[i] for j in first):
            first.append(i)
    rest = set(first)
    straight = [i for i in range(len(angles)) if angles[i] == 0]
    return first + [i for i in interleaved if i not in rest] + straight


def _worst_ranking(predictions: Sequence[dict[str, Any]], helper: Any) -> list[int]:
    scores = np.empty(len(predictions))
    for i, p in enumerate(predictions):
        gt = helper.get_future_for_agent(p["instance"], p["sample"], 6, in_agent_frame=False)
        scores[i] = np.min(np.linalg.norm(np.asarray(p["prediction"]) - gt[None], axis=-1).mean(-1))
    return [int(i) for i in np.argsort(-scores, kind="stable")]


def select_samples(
    predictions: Sequence[dict[str, Any]], helper: Any, n: int, how: str = "spread"
) -> list[int]:
    """Indices of ``n`` submission entries to draw: ``spread`` (evenly over the split), ``turning``
    (half the panels agents that turn most, left and right in turn and each from another scene, the rest
    spread), ``worst`` (largest minADE over all modes); each agent once while there are enough."""
    m = len(predictions)
    n = min(n, m)
    spread = [int(i) for i in np.linspace(0, m - 1, n).round()] if n > 0 else []
    if how == "spread":
        return spread
    if how not in ("turning", "worst"):
        raise VisualizeError(f"unknown selection {how!r}; choose spread, turning or worst")
    ranked = _worst_ranking(predictions, helper) if how == "worst" else _turning_ranking(predictions, helper)
    chosen: list[int] = []
    agents: set[str] = set()
    quota = n if how == "worst" else n // 2
    for pool, limit in ((ranked, quota), (spread, n), (ranked, n)):  # one panel per agent while possible
        for i in pool:
            if len(chosen) >= limit:
                break
            if i not in chosen and predictions[i]["instance"] not in agents:
                chosen.append(i)
                agents.add(predictions[i]["instance"])
    for i in ranked:  # fewer agents than panels: allow repeats
        if len(chosen) >= n:
            break
        if i not in chosen:
            chosen.append(i)
    return chosen


def plot_prediction_grid(
    predictions: Sequence[dict[str, Any]],
    helper: Any,
    rasterizer: Any,
    geometry: RasterGeometry,
    indices: Sequence[int],
    cols: int = 4,
    title: str = "",
    layer: str = "drivable+lane",
    top_k: int = 5,
) -> plt.Figure:
    """The paper's figure 7: for each chosen entry of a (global-frame) submission, the ``layer`` raster,
    the agent, the ground truth and the ``top_k`` most probable modes (opacity by probability)."""
    rows = max(1, math.ceil(len(indices) / cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.3 * cols, 3.75 * rows), squeeze=False, layout="constrained"
    )
    for ax in axes.ravel():
        ax.axis("off")
    for ax, idx in zip(axes.ravel(), indices, strict=False):
        _prediction_panel(ax, predictions[idx], idx, helper, rasterizer, geometry, layer, top_k)
    handles, _ = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(handles=handles + raster_key(), loc="outside lower center", ncol=5, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def _prediction_panel(ax: Any, p: dict[str, Any], idx: int, helper: Any, rasterizer: Any,
                      geometry: RasterGeometry, layer: str, top_k: int) -> None:
    """One submission entry ``p`` over its ``layer`` raster: modes, ground truth, the agent's box."""
    from matplotlib import patheffects
    from nuscenes.prediction.helper import convert_global_coords_to_local

    from data.submission import NUM_STEPS

    outline = [patheffects.Stroke(linewidth=3.4, foreground="white"), patheffects.Normal()]
    inst, samp = p["instance"], p["sample"]
    ann = helper.get_sample_annotation(inst, samp)
    image = to_hwc(rasterizer.branch_images(inst, samp, [layer])[0])
    ax.imshow(image, interpolation="nearest")
    ax.imshow(np.ones_like(image, dtype=np.float32), alpha=0.45)  # dim the raster so overlays read
    pred = np.asarray(p["prediction"], dtype=np.float64)  # [K, 12, 2] global
    prob = np.asarray(p["probabilities"], dtype=np.float64)
    order = np.argsort(-prob)[:top_k]
    p_max = prob[order[0]] if prob[order[0]] > 0 else 1.0
    gt = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
    min_ade = (
        float(np.min(np.linalg.norm(pred[order] - gt[None], axis=-1).mean(-1)))
        if gt.shape == (NUM_STEPS, 2)
        else float("nan")
    )
    for rank, m in enumerate(order[::-1]):  # most probable drawn last, on top
        local = convert_global_coords_to_local(pred[m], ann["translation"], ann["rotation"])
        px = geometry.to_pixels(np.vstack([[0.0, 0.0], local]))
        alpha = 0.25 + 0.75 * float(prob[m] / p_max)
        ax.plot(px[:, 0], px[:, 1], "-o", color=MODE_COLOR, alpha=alpha, lw=1.8, ms=2.2,
                label="predicted modes" if rank == len(order) - 1 else None)
    if gt.size:
        local_gt = convert_global_coords_to_local(gt, ann["translation"], ann["rotation"])
        px = geometry.to_pixels(np.vstack([[0.0, 0.0], local_gt]))
        ax.plot(px[:, 0], px[:, 1], "-o", color=GT_COLOR, lw=2.0, ms=2.5, label="ground truth",
                path_effects=outline)
    box = geometry.to_pixels(_agent_box(helper, inst, samp))
    ax.fill(box[:, 0], box[:, 1], fc=AGENT_COLOR, ec="black", lw=0.8, label="agent")
    h, w = image.shape[:2]
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    scale_bar(ax, geometry)
    ax.set_title(f"agent {idx}: minADE{len(order)} {min_ade:.2f} m, top mode p = {prob[order[0]]:.2f}",
                 fontsize=8)


def plot_layers(
    rasterizer: Any, instance: str, sample: str, branch_layers: Sequence[str], title: str = ""
) -> plt.Figure:
    """The five base layers and the branch inputs of one sample, one panel each."""
    base = rasterizer.base_layers(instance, sample)
    branches = rasterizer.branch_images(instance, sample, list(branch_layers))
    panels = [(f"base: {k}", v) for k, v in base.items()]
    panels += [(f"branch {i + 1}: {name}", branches[i]) for i, name in enumerate(branch_layers)]
    cols = max(len(base), len(branch_layers))
    fig, axes = plt.subplots(2, cols, figsize=(2.6 * cols, 5.9), squeeze=False, layout="constrained")
    for ax in axes.ravel():
        ax.axis("off")
    for i, (name, img) in enumerate(panels[: len(base)]):
        axes[0, i].imshow(to_hwc(img), interpolation="nearest")
        axes[0, i].set_title(name, fontsize=9)
    for i, (name, img) in enumerate(panels[len(base) :]):
        axes[1, i].imshow(to_hwc(img), interpolation="nearest")
        axes[1, i].set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def plot_fusion_grid(
    images: np.ndarray,
    fused: tuple[np.ndarray, np.ndarray],
    hypotheses: Sequence[tuple[np.ndarray, np.ndarray]],
    targets: np.ndarray,
    geometry: RasterGeometry,
    branch_names: Sequence[str],
    top_k: int = 5,
    title: str = "",
    row_labels: Sequence[str] | None = None,
) -> plt.Figure:
    """One row a sample: the fused modes, then each branch's own hypotheses over that branch's input.

    images [S, N, 3, H, W] uint8 (the branch inputs); fused (trajectories [S, K, 12, 2], logits [S, K]);
    hypotheses: N of (trajectories [S, K_b, 12, 2], logits [S, K_b]); targets [S, 12, 2]; all in the agent
    frame. Each panel draws its ``top_k`` most probable trajectories (opacity by probability) and the
    ground truth, and names its minADE over them; ``row_labels`` name the rows (which agent)."""
    from matplotlib.lines import Line2D

    s, n = images.shape[:2]
    fig, axes = plt.subplots(s, n + 1, figsize=(2.9 * (n + 1), 3.1 * s + 0.6), squeeze=False,
                             layout="constrained")
    pairs = zip(branch_names, hypotheses, strict=True)
    columns = [("fused (over branch 1's input)", fused, 0),
               *((f"branch {i + 1}: {name}", h, i) for i, (name, h) in enumerate(pairs))]
    for row in range(s):
        for col, (name, (traj, logits), layer) in enumerate(columns):
            ax = axes[row, col]
            _fusion_panel(ax, images[row, layer], traj[row], logits[row], targets[row], geometry, top_k, name)
            if col == 0:
                scale_bar(ax, geometry)
                if row_labels is not None:
                    ax.text(-0.04, 0.5, row_labels[row], rotation=90, ha="right", va="center", fontsize=9,
                            transform=ax.transAxes)
    handles = [Line2D([], [], color=MODE_COLOR, marker="o", ms=3,
                      label=f"top-{top_k} modes / hypotheses (opacity by probability)"),
               Line2D([], [], color=GT_COLOR, marker="o", ms=3, label="ground truth")]
    handles += raster_key() + agents_key()
    fig.legend(handles=handles, loc="outside lower center", ncol=5, fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


def _fusion_panel(ax: Any, image: np.ndarray, traj: np.ndarray, logits: np.ndarray, target: np.ndarray,
                  geometry: RasterGeometry, top_k: int, name: str) -> None:
    """One panel: ``traj`` [K, 12, 2] with ``logits`` [K] over ``image`` [3, H, W], and the ``target``."""
    from matplotlib import patheffects

    outline = [patheffects.Stroke(linewidth=3.4, foreground="white"), patheffects.Normal()]
    ax.axis("off")
    image = to_hwc(image)
    ax.imshow(image, interpolation="nearest")
    ax.imshow(np.ones_like(image, dtype=np.float32), alpha=0.45)
    z = logits - logits.max()
    prob = np.exp(z) / np.exp(z).sum()
    order = np.argsort(-prob)[:top_k]
    for m in order[::-1]:
        px = geometry.to_pixels(np.vstack([[0.0, 0.0], traj[m]]))
        alpha = 0.25 + 0.75 * prob[m] / prob[order[0]]
        ax.plot(px[:, 0], px[:, 1], "-o", color=MODE_COLOR, alpha=alpha, lw=1.6, ms=2.0)
    px = geometry.to_pixels(np.vstack([[0.0, 0.0], target]))
    ax.plot(px[:, 0], px[:, 1], "-o", color=GT_COLOR, lw=1.8, ms=2.2, path_effects=outline)
    ade = np.linalg.norm(traj[order] - target[None], axis=-1).mean(-1).min()
    h, w = image.shape[:2]
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_title(f"{name}\nminADE{len(order)} {ade:.2f} m", fontsize=8)
