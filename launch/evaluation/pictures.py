"""The pictures of ``parallelnet visualize``, each written as a PNG (atomically): a run's predictions over
the map (figure 7, from its evaluated ``submission.json``), each branch's hypotheses beside the fused modes,
one sample's layer inputs (figure 3), the world map with tracks, and all of them for one run."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from launch import runs
from launch.config import RunConfig, load_config
from launch.evaluation.plot_curves import plot_training_curves
from launch.evaluation.plot_map import plot_world_map
from launch.evaluation.plots import (
    PAPER_BRANCHES,
    VisualizeError,
    geometry_of,
    make_rasterizer,
    plot_fusion_grid,
    plot_layers,
    plot_prediction_grid,
    save_figure,
    select_samples,
)
from launch.training.build import build_dataset, load_run_model


def _load_run_eval(run_dir: Path, split: str | None) -> tuple[list[dict], dict[str, Any], Path]:
    summary_path = runs.find_summary(run_dir, split)
    if summary_path is None:
        raise VisualizeError(
            f"{run_dir} has no evaluation for split {split or '(any)'}; run "
            f"`parallelnet evaluate --run {run_dir}" + (f" --split {split}`" if split else "`")
        )
    summary = json.loads(summary_path.read_text())
    with open(runs.submission_of(summary_path)) as f:
        predictions = json.load(f)
    return predictions, summary, summary_path.parent


def _run_config(summary: dict[str, Any]) -> Any | None:
    cfg_path = summary.get("config")
    if not cfg_path or not Path(cfg_path).is_file():
        return None
    return load_config(str(cfg_path), [])


def draw_predictions(
    run_dir: Path,
    out: Path,
    split: str | None = None,
    n: int = 8,
    cols: int = 4,
    select: str = "spread",
    top_k: int = 5,
) -> Path:
    """Figure 7 for an evaluated run (or physics baseline) folder."""
    from data.nuscenes_io import open_nuscenes

    predictions, summary, _ = _load_run_eval(run_dir, split)
    _nusc, helper = open_nuscenes(summary["dataroot"], summary["version"])
    cfg = _run_config(summary)
    rasterizer = make_rasterizer(summary["dataroot"], summary["version"], cfg)
    geometry = geometry_of(rasterizer.config)
    indices = select_samples(predictions, helper, n, select)
    metrics = summary.get("metrics", {})
    ade5 = metrics.get("MinADEK_5")
    picked = {"spread": "spread over the split", "worst": "the worst predicted",
              "turning": "half of them the most turning agents, from distinct scenes"}[select]
    title = (
        f"{summary.get('arch', '')} run {Path(run_dir).name}, {len(indices)} agents of {summary['split']} "
        f"({picked})" + (f"; the split's minADE5 {ade5:.2f} m" if ade5 is not None else "")
    )
    fig = plot_prediction_grid(
        predictions, helper, rasterizer, geometry, indices, cols=cols, title=title, top_k=top_k
    )
    return save_figure(fig, out)


def draw_fusion(run_dir: Path, out: Path, split: str | None = None, n: int = 4, top_k: int = 5) -> Path:
    """Each branch's own hypotheses beside the fused modes, for ``n`` agents spread over ``split``
    (``launch.evaluation.plots.plot_fusion_grid``): what the fusion keeps, moves and drops."""
    import numpy as np
    import torch

    from data.nuscenes_io import default_splits

    model, cfg = load_run_model(run_dir)
    if not hasattr(model, "forward_with_hypotheses"):
        raise VisualizeError(f"{run_dir} is a {cfg.model.arch} run: only ParallelNet has branch hypotheses")
    split = split or default_splits(cfg.data.version)[1]
    cfg.data.cache = ""  # draw from the dataroot itself
    ds = build_dataset(cfg, split)
    rows = [int(i) for i in np.linspace(0, len(ds) - 1, min(n, len(ds))).round()]
    batch = torch.utils.data.default_collate([ds[i] for i in rows])
    with torch.no_grad():
        traj, logits, hyps = model.forward_with_hypotheses(batch["images"], batch["state"])
    geometry = geometry_of(cfg.raster.to_raster_config())
    title = (f"{Path(run_dir).name}: what the fusion keeps of each branch's hypotheses "
             f"({len(rows)} agents spread over {split})")
    fig = plot_fusion_grid(
        batch["images"].numpy(), (traj.numpy(), logits.numpy()),
        [(h.trajectories.numpy(), h.logits.numpy()) for h in hyps], batch["target"].numpy(), geometry,
        list(cfg.model.branch_layers), top_k, title, row_labels=[f"agent {i} of {split}" for i in rows],
    )
    return save_figure(fig, out)


def draw_layers(
    dataroot: str | Path,
    version: str,
    out: Path,
    split: str | None = None,
    index: int = 0,
    branch_layers: Sequence[str] = PAPER_BRANCHES,
    cfg: Any | None = None,
) -> Path:
    """Figure 3: the base layers and branch inputs of the ``index``-th challenge agent of a split."""
    from data.nuscenes_io import default_splits, split_tokens

    split = split or default_splits(version)[1]
    tokens = split_tokens(split, dataroot)
    if not 0 <= index < len(tokens):
        raise VisualizeError(f"--index {index} is outside the split ({len(tokens)} agents)")
    instance, sample = tokens[index].split("_")
    rasterizer = make_rasterizer(dataroot, version, cfg)
    fig = plot_layers(
        rasterizer,
        instance,
        sample,
        branch_layers,
        title=f"layer inputs of agent {index} of {split} ({instance[:8]}..., {sample[:8]}...)",
    )
    return save_figure(fig, out)


def draw_map(
    dataroot: str | Path, version: str, out: Path, split: str | None = None, map_name: str | None = None
) -> Path:
    """The world map of the location with the most scenes of ``split`` (all scenes when None)."""
    from nuscenes.utils.splits import create_splits_scenes

    from data.nuscenes_io import open_nuscenes

    nusc, _ = open_nuscenes(dataroot, version)
    names = None
    if split:
        if split in ("train", "train_val"):  # the challenge's parts of the train scenes
            names = set(create_splits_scenes()["train"])
        else:
            names = set(create_splits_scenes().get(split, []))
    return save_figure(plot_world_map(nusc, dataroot, map_name, names), out)


def draw_all(run_dir: Path, out_dir: Path, split: str | None = None) -> list[Path]:
    """predictions.png, layers.png, curves.png and map.png for one evaluated run."""
    _, summary, _ = _load_run_eval(run_dir, split)
    cfg = _run_config(summary)
    branches = list(summary.get("branch_layers") or PAPER_BRANCHES)
    out_dir = Path(out_dir)
    paths = [
        draw_predictions(run_dir, out_dir / "predictions.png", summary["split"]),
        draw_layers(
            summary["dataroot"],
            summary["version"],
            out_dir / "layers.png",
            summary["split"],
            0,
            branches,
            cfg,
        ),
    ]
    if runs.metrics_file(run_dir).is_file():
        paths.append(
            save_figure(plot_training_curves({Path(run_dir).name: Path(run_dir)}), out_dir / "curves.png")
        )
    paths.append(draw_map(summary["dataroot"], summary["version"], out_dir / "map.png", summary["split"]))
    return paths


def layer_inputs(run: Path | None, dataroot: str | None, version: str | None,
                 layers: list[str] | None) -> tuple[str, str, list[str], RunConfig | None]:
    """``visualize layers``' dataroot, version, branch layers and raster config: the flags', completed
    from ``run``'s config (when given); ``VisualizeError`` without a dataroot and version."""
    cfg = None
    if run is not None:
        cfg = load_config(str(runs.config_file(run)), [])
        dataroot = dataroot or cfg.data.dataroot
        version = version or cfg.data.version
        layers = layers or list(cfg.model.branch_layers)
    if not (dataroot and version):
        raise VisualizeError("layers needs --dataroot and --version (or --run)")
    return dataroot, version, list(layers or PAPER_BRANCHES), cfg
