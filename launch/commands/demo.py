"""The end-to-end demo (``make demo``): world, training, evaluation, pictures, report.

    parallelnet demo                      # everything, about 17 minutes on a 2-core CPU (far more if loaded)
    parallelnet demo --preset mini        # a few minutes: the mini world, fewer steps (a smoke run)

Each stage is a ``parallelnet`` command in its own process (``launch.experiments.demo``); a stage whose
outputs exist is skipped (``--fresh`` redoes everything); the report is ``report/REPORT.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from launch.commands.options import add_set_option
from launch.console import stdout
from launch.experiments.demo import DEMO_MAX_STEPS, demo_plan, run_stages, stage_table
from launch.experiments.demo_report import write_report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet demo`` options."""
    parser.add_argument("--preset", default="small", choices=("mini", "small", "full"), help="world preset")
    parser.add_argument("--world", type=Path, default=None, help="world folder (default: worlds/PRESET)")
    parser.add_argument("--runs", type=Path, default=Path("runs/demo"), help="run folders")
    parser.add_argument("--report", type=Path, default=Path("report"), help="report folder")
    parser.add_argument("--nproc", type=int, default=2, help="branch-parallel processes for ParallelNet")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--max-steps",
        type=int,
        default=DEMO_MAX_STEPS,
        help="cap the training steps of both models (0: the quick preset's epochs)",
    )
    parser.add_argument("--epochs", type=int, default=None, help="epochs of both models (default: quick's)")
    add_set_option(parser, "extra config override for both trainings (repeat)")
    parser.add_argument("--fresh", action="store_true", help="redo every stage, even those already done")


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet demo``: 0, or 1 when a stage failed (the report is written either way)."""
    plan = demo_plan(args.preset, args.world, args.runs, args.report, args.nproc, args.seed, args.max_steps,
                     args.epochs, args.overrides)
    stages, seconds, failed = run_stages(plan, args.fresh)
    report = write_report(plan, stages, seconds)
    stdout.print(stage_table(stages))
    stdout.print(f"[bold]report: {report.resolve()}[/]")
    if failed:
        stdout.print(f"[bold red]the demo is incomplete: {failed} failed[/]")
        return 1
    return 0
