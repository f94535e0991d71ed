"""The figures of ``parallelnet visualize``: prediction grids over the map, layer inputs, training
curves, the world map with tracks (matplotlib, Agg backend; ``save_figure`` writes a PNG atomically)."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data.atomic import atomic_path, read_jsonl  # noqa: E402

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


def _hwc(image: np.ndarray) -> np.ndarray:
    """[3, H, W] or [H, W, 3] uint8 -> [H, W, 3]."""
    image = np.asarray(image)
    return np.transpose(image, (1, 2, 0)) if image.shape[0] == 3 and image.shape[-1] != 3 else image


# --------------------------------------------------------------------------------------------------
# Figure 7: predictions over the raster
# --------------------------------------------------------------------------------------------------


def _agent_box(helper: Any, instance: str, sample: str) -> np.ndarray:
    """The agent's footprint corners in its own frame [4, 2] (x right, y ahead)."""
    ann = helper.get_sample_annotation(instance, sample)
    w, length = float(ann["size"][0]), float(ann["size"][1])
    return np.array([[-w / 2, -length / 2], [w / 2, -length / 2], [w / 2, length / 2], [-w / 2, length / 2]])


def select_samples(
    predictions: Sequence[dict[str, Any]], helper: Any, n: int, how: str = "spread"
) -> list[int]:
    """Indices of ``n`` submission entries to draw: ``spread`` (evenly over the split), ``turning``
    (half the panels the agents whose ground truth turns most, the rest spread), ``worst`` (largest
    minADE over all modes); ``turning`` and ``worst`` show each agent once while there are enough."""
    from nuscenes.prediction.helper import convert_global_coords_to_local

    m = len(predictions)
    n = min(n, m)
    spread = [int(i) for i in np.linspace(0, m - 1, n).round()] if n > 0 else []
    if how == "spread":
        return spread
    if how not in ("turning", "worst"):
        raise VisualizeError(f"unknown selection {how!r}; choose spread, turning or worst")
    scores = np.empty(m)
    for i, p in enumerate(predictions):
        gt = helper.get_future_for_agent(p["instance"], p["sample"], 6, in_agent_frame=False)
        if how == "worst":
            pred = np.asarray(p["prediction"])
            scores[i] = np.min(np.linalg.norm(pred - gt[None], axis=-1).mean(-1))
        else:
            ann = helper.get_sample_annotation(p["instance"], p["sample"])
            local = convert_global_coords_to_local(gt, ann["translation"], ann["rotation"])
            scores[i] = abs(math.atan2(local[-1, 0], max(local[-1, 1], 1e-3))) if len(local) else 0.0
    ranked = [int(i) for i in np.argsort(-scores, kind="stable")]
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
    from matplotlib import patheffects
    from nuscenes.prediction.helper import convert_global_coords_to_local

    from data.submission import NUM_STEPS

    outline = [patheffects.Stroke(linewidth=3.4, foreground="white"), patheffects.Normal()]
    rows = max(1, math.ceil(len(indices) / cols))
    fig, axes = plt.subplots(
        rows, cols, figsize=(3.3 * cols, 3.75 * rows), squeeze=False, layout="constrained"
    )
    for ax in axes.ravel():
        ax.axis("off")
    for ax, idx in zip(axes.ravel(), indices, strict=False):
        p = predictions[idx]
        inst, samp = p["instance"], p["sample"]
        ann = helper.get_sample_annotation(inst, samp)
        image = _hwc(rasterizer.branch_images(inst, samp, [layer])[0])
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
            ax.plot(
                px[:, 0],
                px[:, 1],
                "-o",
                color=MODE_COLOR,
                alpha=alpha,
                lw=1.8,
                ms=2.2,
                label="predicted modes" if rank == len(order) - 1 else None,
            )
        if gt.size:
            local_gt = convert_global_coords_to_local(gt, ann["translation"], ann["rotation"])
            px = geometry.to_pixels(np.vstack([[0.0, 0.0], local_gt]))
            ax.plot(
                px[:, 0],
                px[:, 1],
                "-o",
                color=GT_COLOR,
                lw=2.0,
                ms=2.5,
                label="ground truth",
                path_effects=outline,
            )
        box = geometry.to_pixels(_agent_box(helper, inst, samp))
        ax.fill(box[:, 0], box[:, 1], fc=AGENT_COLOR, ec="black", lw=0.8, label="agent")
        h, w = image.shape[:2]
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_title(f"#{idx}  minADE{len(order)} {min_ade:.2f} m  p1 {prob[order[0]]:.2f}", fontsize=8)
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=9, frameon=False)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig


# --------------------------------------------------------------------------------------------------
# Figure 3: the layer inputs of one sample
# --------------------------------------------------------------------------------------------------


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
        axes[0, i].imshow(_hwc(img), interpolation="nearest")
        axes[0, i].set_title(name, fontsize=9)
    for i, (name, img) in enumerate(panels[len(base) :]):
        axes[1, i].imshow(_hwc(img), interpolation="nearest")
        axes[1, i].set_title(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


# --------------------------------------------------------------------------------------------------
# Training curves
# --------------------------------------------------------------------------------------------------


def read_metrics_jsonl(path: Path) -> list[dict[str, Any]]:
    """Rows of a run's ``metrics.jsonl`` (a partial last line from a live run is skipped)."""
    return read_jsonl(path)


_VAL_KEYS = ("minADE_5", "minADE_10", "MissRate_5", "MissRate_10", "minFDE_1")


def _val_value(row: dict[str, Any], key: str) -> float | None:
    for k in (f"val_{key}", key, f"val/{key}"):
        if k in row and isinstance(row[k], int | float):
            return float(row[k])
    val = row.get("val")
    if isinstance(val, dict) and isinstance(val.get(key), int | float):
        return float(val[key])
    return None


def plot_training_curves(runs: dict[str, Path]) -> plt.Figure:
    """Training loss, validation displacement errors, validation miss rates and throughput against the
    step; one colour a run, one line style a metric (markers when there are few points)."""
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.2), layout="constrained")
    ax_loss, ax_ade, ax_mr, ax_thr = axes
    colors = plt.get_cmap("tab10")
    any_val = False
    for r_i, (label, run_dir) in enumerate(runs.items()):
        color = colors(r_i % 10)
        path = Path(run_dir) / "metrics.jsonl"
        if not path.is_file():
            raise VisualizeError(f"{path} does not exist; train the run first (`parallelnet train`)")
        rows = read_metrics_jsonl(path)
        is_val = [
            r.get("kind") == "val" or "val_loss" in r or _val_value(r, "minADE_5") is not None for r in rows
        ]
        train = [r for r, v in zip(rows, is_val, strict=True) if not v and "loss" in r and "step" in r]
        val = [r for r, v in zip(rows, is_val, strict=True) if v]
        if train:
            steps = np.array([r["step"] for r in train])
            loss = np.array([r["loss"] for r in train], dtype=np.float64)
            few = len(loss) < 20
            ax_loss.plot(
                steps,
                loss,
                "-o" if few else "-",
                color=color,
                alpha=1.0 if few else 0.3,
                lw=1,
                ms=4,
                label=label if few else None,
            )
            if not few:
                w = max(2, len(loss) // 20)
                smooth = np.convolve(loss, np.ones(w) / w, mode="valid")
                ax_loss.plot(steps[w - 1 :], smooth, color=color, lw=2, label=f"{label} (mean of {w})")
            thr = [(r["step"], r["samples_per_s"]) for r in train if "samples_per_s" in r]
            if thr:
                ax_thr.plot(
                    *zip(*thr, strict=True), "-o" if len(thr) < 20 else "-", ms=4, color=color, label=label
                )
        if val and any("val_loss" in r for r in val):
            pts = [(r.get("step", i), r["val_loss"]) for i, r in enumerate(val) if "val_loss" in r]
            ax_loss.plot(*zip(*pts, strict=True), "--s", color=color, ms=5, label=f"{label} val_loss")
        for ax, keys in (
            (ax_ade, (("minADE_5", "-o"), ("minADE_10", "--s"), ("minFDE_1", ":^"))),
            (ax_mr, (("MissRate_5", "-o"), ("MissRate_10", "--s"))),
        ):
            for key, style in keys:
                pts = [
                    (r.get("step", i), _val_value(r, key))
                    for i, r in enumerate(val)
                    if _val_value(r, key) is not None
                ]
                if pts:
                    any_val = True
                    ax.plot(*zip(*pts, strict=True), style, color=color, ms=5, label=f"{label} {key}")
    ax_loss.set(title="loss (train; val dashed)", xlabel="step", ylabel="loss")
    ax_loss.set_yscale("log")
    ax_ade.set(title="validation displacement (fast metrics)", xlabel="step", ylabel="metres")
    ax_mr.set(title="validation miss rate (2 m)", xlabel="step", ylabel="fraction", ylim=(0, 1.02))
    ax_thr.set(title="training throughput", xlabel="step", ylabel="samples/s")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if not any_val:
        for ax in (ax_ade, ax_mr):
            ax.text(0.5, 0.5, "no validation rows yet", ha="center", va="center", transform=ax.transAxes)
    return fig


# --------------------------------------------------------------------------------------------------
# World map with agent tracks
# --------------------------------------------------------------------------------------------------


def plot_world_map(
    nusc: Any,
    dataroot: str | Path,
    map_name: str | None = None,
    scene_names: set[str] | None = None,
    max_tracks: int = 400,
) -> plt.Figure:
    """One map location: drivable area, lanes, ped crossings, walkways, and the annotated tracks of
    vehicles (blue) and pedestrians (green) of its scenes (optionally only ``scene_names``)."""
    from matplotlib.patches import Polygon as MplPolygon

    from data.nuscenes_io import open_map

    scenes_by_map: dict[str, list[dict]] = defaultdict(list)
    for scene in nusc.scene:
        if scene_names is not None and scene["name"] not in scene_names:
            continue
        location = nusc.get("log", scene["log_token"])["location"]
        scenes_by_map[location].append(scene)
    if not scenes_by_map:
        raise VisualizeError("no scenes to draw (is the split empty for this dataroot?)")
    if map_name is None:
        map_name = max(scenes_by_map, key=lambda k: len(scenes_by_map[k]))
    if map_name not in scenes_by_map:
        raise VisualizeError(
            f"map {map_name!r} has no scenes here; maps with scenes: {sorted(scenes_by_map)}"
        )
    nmap = open_map(dataroot, map_name)
    fig, ax = plt.subplots(figsize=(10, 10))
    styles = (
        ("drivable_area", "#d4d4d4", 1.0),
        ("ped_crossing", "#f4c542", 0.8),
        ("walkway", "#b7dfb3", 0.8),
    )
    for layer, color, alpha in styles:
        for rec in getattr(nmap, layer):
            tokens = rec.get("polygon_tokens") or ([rec["polygon_token"]] if "polygon_token" in rec else [])
            for tok in tokens:
                poly = nmap.extract_polygon(tok)
                if poly.is_empty:
                    continue
                ax.add_patch(
                    MplPolygon(
                        np.asarray(poly.exterior.coords)[:, :2], closed=True, fc=color, ec="none", alpha=alpha
                    )
                )
                for hole in poly.interiors:
                    ax.add_patch(
                        MplPolygon(np.asarray(hole.coords)[:, :2], closed=True, fc="white", ec="none")
                    )
    for rec in nmap.lane + nmap.lane_connector:  # lane outlines only: the road stays readable
        poly = nmap.extract_polygon(rec["polygon_token"])
        if not poly.is_empty:
            ax.add_patch(
                MplPolygon(
                    np.asarray(poly.exterior.coords)[:, :2],
                    closed=True,
                    fc="none",
                    ec="#8c9fc4",
                    lw=0.4,
                    alpha=0.8,
                )
            )
    tracks: dict[str, list[tuple[float, float, int]]] = defaultdict(list)
    categories: dict[str, str] = {}
    scenes = scenes_by_map[map_name]
    for scene in scenes:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                tracks[ann["instance_token"]].append(
                    (ann["translation"][0], ann["translation"][1], sample["timestamp"])
                )
                categories[ann["instance_token"]] = ann["category_name"]
            token = sample["next"]
    rng = np.random.default_rng(0)
    keys = sorted(tracks)
    if len(keys) > max_tracks:
        keys = sorted(rng.choice(keys, max_tracks, replace=False).tolist())
    n_veh = n_ped = 0
    cmap = plt.get_cmap("tab10")
    for k in keys:
        pts = np.array(sorted(tracks[k], key=lambda t: t[2]))[:, :2]
        is_ped = categories[k].startswith("human")
        n_ped += is_ped
        n_veh += not is_ped
        color = "#2ca02c" if is_ped else cmap(n_veh % 10 if n_veh % 10 != 2 else 0)
        ax.plot(pts[:, 0], pts[:, 1], "-", lw=1.0 if is_ped else 1.3, alpha=0.8, color=color)
        if len(pts) >= 2 and not is_ped:  # direction of travel at the track's end
            ax.annotate(
                "", xy=pts[-1], xytext=pts[-2], arrowprops={"arrowstyle": "->", "color": color, "lw": 1.0}
            )
    ego = np.array(
        [
            nusc.get(
                "ego_pose",
                nusc.get("sample_data", nusc.get("sample", s["first_sample_token"])["data"]["LIDAR_TOP"])[
                    "ego_pose_token"
                ],
            )["translation"][:2]
            for s in scenes
        ]
    )
    ax.plot(ego[:, 0], ego[:, 1], "*", color=AGENT_COLOR, ms=8, label="scene start (ego)")
    ax.plot([], [], "-", color=cmap(0), label=f"vehicle tracks ({n_veh}, one colour each, arrow at end)")
    ax.plot([], [], "-", color="#2ca02c", label=f"pedestrian tracks ({n_ped})")
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set(
        xlabel="x (m, global)",
        ylabel="y (m, global)",
        title=f"{map_name}: {len(scenes)} scenes, {len(tracks)} tracked agents (showing {len(keys)})",
    )
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------------
# What the fusion does: each branch's own hypotheses beside the fused modes
# --------------------------------------------------------------------------------------------------


def plot_fusion_grid(
    images: np.ndarray,
    fused: tuple[np.ndarray, np.ndarray],
    hypotheses: Sequence[tuple[np.ndarray, np.ndarray]],
    targets: np.ndarray,
    geometry: RasterGeometry,
    branch_names: Sequence[str],
    top_k: int = 5,
    title: str = "",
) -> plt.Figure:
    """One row a sample: the fused modes, then each branch's own hypotheses over that branch's input.

    images [S, N, 3, H, W] uint8 (the branch inputs); fused (trajectories [S, K, 12, 2], logits [S, K]);
    hypotheses: N of (trajectories [S, K_b, 12, 2], logits [S, K_b]); targets [S, 12, 2]; all in the agent
    frame. Each panel draws its ``top_k`` most probable trajectories (opacity by probability) and the
    ground truth, and names its minADE over them."""
    from matplotlib import patheffects

    outline = [patheffects.Stroke(linewidth=3.4, foreground="white"), patheffects.Normal()]
    s, n = images.shape[:2]
    fig, axes = plt.subplots(s, n + 1, figsize=(2.9 * (n + 1), 3.1 * s), squeeze=False, layout="constrained")
    pairs = zip(branch_names, hypotheses, strict=True)
    columns = [("fused", fused, 0), *((name, h, i) for i, (name, h) in enumerate(pairs))]
    for row in range(s):
        for col, (name, (traj, logits), layer) in enumerate(columns):
            ax = axes[row, col]
            ax.axis("off")
            image = _hwc(images[row, layer])
            ax.imshow(image, interpolation="nearest")
            ax.imshow(np.ones_like(image, dtype=np.float32), alpha=0.45)
            z = logits[row] - logits[row].max()
            prob = np.exp(z) / np.exp(z).sum()
            order = np.argsort(-prob)[:top_k]
            for m in order[::-1]:
                px = geometry.to_pixels(np.vstack([[0.0, 0.0], traj[row, m]]))
                alpha = 0.25 + 0.75 * prob[m] / prob[order[0]]
                ax.plot(px[:, 0], px[:, 1], "-o", color=MODE_COLOR, alpha=alpha, lw=1.6, ms=2.0)
            px = geometry.to_pixels(np.vstack([[0.0, 0.0], targets[row]]))
            ax.plot(px[:, 0], px[:, 1], "-o", color=GT_COLOR, lw=1.8, ms=2.2, path_effects=outline)
            ade = np.linalg.norm(traj[row, order] - targets[row][None], axis=-1).mean(-1).min()
            h, w = image.shape[:2]
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
            ax.set_title(f"{name}  minADE{len(order)} {ade:.2f} m", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    return fig
