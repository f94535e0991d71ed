"""PNG pictures: predictions over the map, the layer inputs, training curves, the world map with tracks.

    parallelnet visualize predictions --run runs/quick --split val --out report/predictions.png
    parallelnet visualize layers --dataroot worlds/small --version v1.0-trainval --out report/layers.png
    parallelnet visualize curves runs/quick runs/mtp --out report/curves.png
    parallelnet visualize map --dataroot worlds/small --version v1.0-trainval --out report/map.png
    parallelnet visualize all --run runs/quick --out report/figures
    parallelnet visualize fan-in --world-size 4 --out docs/figures/fan-in.png

``predictions`` draws, like the paper's figure 7, a grid of samples: the drivable+lane raster in the
agent frame (heading up), the agent, its ground-truth future and the predicted modes of the run's
evaluated submission (``RUN/eval/SPLIT/submission.json``), each mode's opacity by its probability.
``layers`` shows one sample's five base layers and the branch inputs (figure 3). Every picture is drawn
with matplotlib's Agg backend (no display needed) and written atomically; the figures themselves are
built in ``launch.evaluation`` (``pictures``, ``plots``, ``plot_curves``, ``plot_map``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from launch.console import fail, stdout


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
    p = sub.add_parser("fan-in", help="where the runner puts each branch and the fusion; what crosses ranks")
    p.add_argument("--world-size", type=int, default=4, help="ranks (the runner's placement for them)")
    p.add_argument("--layers", nargs="*", default=None, help="branch layers (default: the paper's four)")
    p.add_argument("--out", type=Path, default=Path("docs/figures/fan-in.png"))
    p = sub.add_parser("all", help="every picture for one evaluated run into a folder")
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--split", default=None)
    p.add_argument("--out", type=Path, default=Path("report/figures"))


def _draw(args: argparse.Namespace) -> list:
    """The PNG files the flags ask for, drawn; ``VisualizeError`` (and friends) when one cannot be."""
    from launch.evaluation import pictures
    from launch.evaluation.plot_curves import plot_training_curves
    from launch.evaluation.plots import save_figure

    if args.picture == "predictions":
        return [pictures.draw_predictions(args.run, args.out, args.split, args.n, args.cols, args.select,
                                          args.top_k)]
    if args.picture == "fusion":
        return [pictures.draw_fusion(args.run, args.out, args.split, args.n, args.top_k)]
    if args.picture == "layers":
        dataroot, version, layers, cfg = pictures.layer_inputs(args.run, args.dataroot, args.version,
                                                               args.layers)
        return [pictures.draw_layers(dataroot, version, args.out, args.split, args.index, layers, cfg)]
    if args.picture == "curves":
        return [save_figure(plot_training_curves({p.name: p for p in args.runs}), args.out)]
    if args.picture == "fan-in":
        from launch.evaluation.plot_fanin import plot_fan_in
        from launch.evaluation.plots import PAPER_BRANCHES

        return [save_figure(plot_fan_in(args.layers or PAPER_BRANCHES, args.world_size), args.out)]
    if args.picture == "map":
        return [pictures.draw_map(args.dataroot, args.version, args.out, args.split, args.map)]
    return pictures.draw_all(args.run, args.out, args.split)


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet visualize``: 0 when every picture was written, 2 with a one-line error."""
    from launch.evaluation.plots import VisualizeError

    try:
        paths = _draw(args)
    except (VisualizeError, ValueError, FileNotFoundError) as err:  # PlacementError is a ValueError
        return fail("visualize", err)
    for p in paths:
        stdout.print(f"wrote {p}")
    return 0
