"""The ``parallelnet`` command: the dispatcher, nothing else.

Each subcommand lives in its own module of ``launch.commands`` exposing ``add_arguments(parser)`` and
``run(args) -> int``.
``main`` imports only the module of the subcommand it runs (``parallelnet --help`` imports none), so the
command starts fast and one subcommand's heavy imports never slow down another; ``build_parser()``
without a name builds every subcommand's full parser (for checking command lines).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "world": (
        "launch.commands.world", "build an embedded SUMO world in the nuScenes format, or --check a dataroot"
    ),
    "rasterize": (
        "launch.commands.rasterize", "rasterize a split's layers into a memory-mapped cache (--parity)"
    ),
    "train": (
        "launch.commands.train", "train ParallelNet or a baseline (single process, --nproc N, or torchrun)"
    ),
    "evaluate": (
        "launch.commands.evaluate", "write a challenge submission for a run and score it with the devkit"
    ),
    "compare": (
        "launch.commands.compare", "baseline comparison and ablation tables from evaluated runs"
    ),
    "bench": ("launch.commands.bench", "throughput-scaling, inference, raster and loss benchmarks"),
    "visualize": (
        "launch.commands.visualize", "PNG pictures: predictions, layer inputs, training curves, world map"
    ),
    "probe": (
        "launch.commands.probe", "retrain a ParallelNet run's fusion alone on its frozen branches (diagnosis)"
    ),
    "demo": ("launch.commands.demo", "the end-to-end demo: world, training, evaluation, report"),
}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each option's default said once: added only where the help text does not already
    name one and the default says something (not ``None``, ``False`` or an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = action.default is None or action.default is False or action.default == []
        if "default" in text.lower() or quiet or action.default == argparse.SUPPRESS:
            return text
        return super()._get_help_string(action) or text


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command's parser: every subcommand in full, or with ``only`` just that one (the others are
    listed by name and help, their modules not imported)."""
    parser = argparse.ArgumentParser(
        prog="parallelnet",
        description="ParallelNet: multi-mode trajectory prediction with one CNN backbone per rasterized "
        "map layer, fused by a Set Transformer, run branch-parallel across processes or GPUs.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in SUBCOMMANDS.items():
        if only is not None and name != only:
            sub.add_parser(name, help=help_text)
            continue
        mod = importlib.import_module(module)
        p = sub.add_parser(
            name,
            help=help_text,
            description=(mod.__doc__ or help_text).strip().splitlines()[0],
            formatter_class=HelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command if command in SUBCOMMANDS else "")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return int(args._module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
