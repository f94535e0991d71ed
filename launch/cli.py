"""The ``parallelnet`` command.

Each subcommand lives in its own module exposing ``add_arguments(parser)`` and ``run(args) -> int``;
they are imported only when used, so ``parallelnet --help`` stays fast and a broken optional
dependency of one subcommand never breaks the others.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "world": ("data.world.cli", "build an embedded SUMO world in the nuScenes format, or --check a dataroot"),
    "rasterize": ("launch.rasterize_cmd", "rasterize a split's layers into a memory-mapped cache (--parity)"),
    "train": ("launch.train", "train ParallelNet or a baseline (single process, --nproc N, or torchrun)"),
    "evaluate": ("launch.evaluate", "write a challenge submission for a run and score it with the devkit"),
    "compare": ("launch.compare", "baseline comparison and ablation tables from evaluated runs"),
    "bench": ("launch.bench", "throughput-scaling, inference, raster and loss benchmarks"),
    "visualize": ("launch.visualize", "PNG pictures: predictions, layer inputs, training curves, world map"),
    "demo": ("launch.demo", "the end-to-end demo: world, training, evaluation, report"),
}


def _available() -> dict[str, tuple[str, str]]:
    found = {}
    for name, (module, help_text) in SUBCOMMANDS.items():
        if importlib.util.find_spec(module) is not None:
            found[name] = (module, help_text)
    return found


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="parallelnet",
        description="ParallelNet: multi-mode trajectory prediction with one CNN backbone per rasterized "
        "map layer, fused by a Set Transformer, run branch-parallel across processes or GPUs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in _available().items():
        mod = importlib.import_module(module)
        description = (mod.__doc__ or help_text).strip().splitlines()[0]
        p = sub.add_parser(
            name,
            help=help_text,
            description=description,
            formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
