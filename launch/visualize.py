"""PNG pictures: predictions over the map, the layer inputs, training curves, the world map with tracks.

    parallelnet visualize predictions --run runs/quick --split val --out report/predictions.png
    parallelnet visualize layers --dataroot worlds/small --version v1.0-trainval --out report/layers.png
    parallelnet visualize curves runs/quick runs/mtp --out report/curves.png
    parallelnet visualize map --dataroot worlds/small --version v1.0-trainval --out report/map.png
    parallelnet visualize all --run runs/quick --out report/figures

``predictions`` draws, like the paper's figure 7, a grid of samples: the drivable+lane raster in the
agent frame (heading up), the agent, its ground-truth future and the predicted modes of the run's
evaluated submission (``RUN/eval/SPLIT/submission.json``), each mode's opacity by its probability.
``layers`` shows one sample's five base layers and the branch inputs (figure 3). Every picture is drawn
with matplotlib's Agg backend (no display needed) and written atomically; the figures themselves are
built in ``launch.plots``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rich.console import Console

from launch.plots import (
    PAPER_BRANCHES,
    VisualizeError,
    geometry_of,
    make_rasterizer,
    plot_fusion_grid,
    plot_layers,
    plot_prediction_grid,
    plot_training_curves,
    plot_world_map,
    save_figure,
    select_samples,
)

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors: one unbroken line, on stderr


def _load_run_eval(run_dir: Path, split: str | None) -> tuple[list[dict], dict[str, Any], Path]:
    from launch.compare import find_summary

    summary_path = find_summary(run_dir, split)
    if summary_path is None:
        raise VisualizeError(
            f"{run_dir} has no evaluation for split {split or '(any)'}; run "
            f"`parallelnet evaluate --run {run_dir}" + (f" --split {split}`" if split else "`")
        )
    summary = json.loads(summary_path.read_text())
    with open(summary_path.parent / "submission.json") as f:
        predictions = json.load(f)
    return predictions, summary, summary_path.parent


def _run_config(summary: dict[str, Any]) -> Any | None:
    cfg_path = summary.get("config")
    if not cfg_path or not Path(cfg_path).is_file():
        return None
    from launch.config import load_config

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
    title = (
        f"{summary.get('arch', '')} ({Path(run_dir).name}) on {summary['split']}: top-{top_k} modes "
        f"(opacity by probability)" + (f", split minADE5 {ade5:.2f} m" if ade5 is not None else "")
    )
    fig = plot_prediction_grid(
        predictions, helper, rasterizer, geometry, indices, cols=cols, title=title, top_k=top_k
    )
    return save_figure(fig, out)


def draw_fusion(run_dir: Path, out: Path, split: str | None = None, n: int = 4, top_k: int = 5) -> Path:
    """Each branch's own hypotheses beside the fused modes, for ``n`` agents spread over ``split``
    (``launch.plots.plot_fusion_grid``): what the fusion keeps, moves and drops."""
    import numpy as np
    import torch

    from data.nuscenes_io import default_splits
    from launch.trainer import build_dataset, load_run_model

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
    title = f"{Path(run_dir).name} on {split}: fused modes and each branch's own top-{top_k}"
    fig = plot_fusion_grid(
        batch["images"].numpy(), (traj.numpy(), logits.numpy()),
        [(h.trajectories.numpy(), h.logits.numpy()) for h in hyps], batch["target"].numpy(), geometry,
        list(cfg.model.branch_layers), top_k, title,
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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet visualize {predictions,layers,curves,map,all}`` options."""
    sub = parser.add_subparsers(dest="picture", metavar="PICTURE", required=True)
    p = sub.add_parser("predictions", help="figure-7 grid of samples with the run's predicted modes")
    p.add_argument("--run", type=Path, required=True, help="evaluated run (or runs/BASELINE) folder")
    p.add_argument("--split", default=None)
    p.add_argument("--n", type=int, default=8, help="number of samples")
    p.add_argument("--cols", type=int, default=4)
    p.add_argument("--select", default="spread", choices=("spread", "turning", "worst"))
    p.add_argument("--top-k", type=int, default=5, help="modes drawn per sample (most probable)")
    p.add_argument("--out", type=Path, default=Path("report/predictions.png"))
    p = sub.add_parser("fusion", help="ParallelNet: each branch's own hypotheses beside the fused modes")
    p.add_argument("--run", type=Path, required=True, help="a ParallelNet run folder (best.pt)")
    p.add_argument("--split", default=None, help="default: the version's reported split (val, mini_val)")
    p.add_argument("--n", type=int, default=4, help="number of agents (rows)")
    p.add_argument("--top-k", type=int, default=5, help="trajectories drawn per panel (most probable)")
    p.add_argument("--out", type=Path, default=Path("report/fusion.png"))
    p = sub.add_parser("layers", help="figure-3 panel: one sample's base layers and branch inputs")
    p.add_argument("--run", type=Path, default=None, help="take dataroot, raster and branches from a run")
    p.add_argument("--dataroot", default=None)
    p.add_argument("--version", default=None)
    p.add_argument("--split", default=None)
    p.add_argument("--index", type=int, default=0, help="which challenge agent of the split")
    p.add_argument("--layers", nargs="*", default=None, help="branch layers (default: the paper's four)")
    p.add_argument("--out", type=Path, default=Path("report/layers.png"))
    p = sub.add_parser("curves", help="training curves from runs' metrics.jsonl")
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, default=Path("report/curves.png"))
    p = sub.add_parser("map", help="a world map with agent tracks")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", required=True)
    p.add_argument("--split", default=None, help="only this split's scenes")
    p.add_argument("--map", default=None, help="map location (default: the one with most scenes)")
    p.add_argument("--out", type=Path, default=Path("report/map.png"))
    p = sub.add_parser("all", help="every picture for one evaluated run into a folder")
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--split", default=None)
    p.add_argument("--out", type=Path, default=Path("report/figures"))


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
    if (Path(run_dir) / "metrics.jsonl").is_file():
        paths.append(
            save_figure(plot_training_curves({Path(run_dir).name: Path(run_dir)}), out_dir / "curves.png")
        )
    paths.append(draw_map(summary["dataroot"], summary["version"], out_dir / "map.png", summary["split"]))
    return paths


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet visualize``."""
    try:
        if args.picture == "predictions":
            paths = [
                draw_predictions(args.run, args.out, args.split, args.n, args.cols, args.select, args.top_k)
            ]
        elif args.picture == "fusion":
            paths = [draw_fusion(args.run, args.out, args.split, args.n, args.top_k)]
        elif args.picture == "layers":
            cfg = None
            dataroot, version, layers = args.dataroot, args.version, args.layers
            if args.run is not None:
                from launch.config import load_config

                cfg = load_config(str(Path(args.run) / "config.toml"), [])
                dataroot = dataroot or cfg.data.dataroot
                version = version or cfg.data.version
                layers = layers or list(cfg.model.branch_layers)
            if not (dataroot and version):
                raise VisualizeError("layers needs --dataroot and --version (or --run)")
            paths = [
                draw_layers(
                    dataroot, version, args.out, args.split, args.index, layers or PAPER_BRANCHES, cfg
                )
            ]
        elif args.picture == "curves":
            paths = [save_figure(plot_training_curves({p.name: p for p in args.runs}), args.out)]
        elif args.picture == "map":
            paths = [draw_map(args.dataroot, args.version, args.out, args.split, args.map)]
        else:
            paths = draw_all(args.run, args.out, args.split)
    except (VisualizeError, ValueError, FileNotFoundError) as err:
        err_console.print(f"[bold red]visualize:[/] {err}")
        return 2
    for p in paths:
        console.print(f"wrote {p}")
    return 0
