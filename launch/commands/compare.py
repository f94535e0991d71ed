"""Comparison and ablation tables (markdown + JSON) in the paper's layout, from evaluated runs or a plan.

    parallelnet compare runs/parallelnet runs/mtp runs/constant_velocity --split val --out report/tables
    parallelnet compare --plan baselines --root runs/paper --dataroot worlds/small --version v1.0-trainval
    parallelnet compare --plan layers --root runs/paper ... --execute   # train + evaluate missing rows
    parallelnet compare --plan study --config study ... --execute         # the seeded, resumable study

Columns are the paper's: minADE5, minADE10, MissRateTop5, MissRateTop10, minFDE1, offRoadRate (the devkit's
names from ``parallelnet evaluate``); every row names its run folder, its config and the commands that
reproduce it. Plans: ``launch.experiments.plans`` (the paper's tables, or a TOML file of ``[[row]]``s) and
``launch.experiments.study``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from launch.console import fail, stdout


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet compare`` options."""
    parser.add_argument(
        "runs",
        nargs="*",
        type=Path,
        help="evaluated run folders (RUN with RUN/eval/SPLIT/summary.json) or evaluation folders",
    )
    parser.add_argument("--labels", nargs="*", default=None, help="row labels for the positional runs")
    parser.add_argument(
        "--plan",
        default=None,
        help="baselines | loss | layers (the paper's tables), study (all three, seeded; "
        "launch/experiments/study.py) "
        "or a plan TOML file with [[row]]s",
    )
    parser.add_argument(
        "--config", default=None,
        help="training config (preset or TOML) for built-in plans (default: paper; study: the study preset)"
    )
    parser.add_argument("--root", type=Path, default=Path("runs"), help="where a plan's run folders live")
    parser.add_argument(
        "--split", default=None, help="split to tabulate (default: val, or the one evaluated)"
    )
    parser.add_argument("--dataroot", default=None, help="dataroot for the plan's train/evaluate commands")
    parser.add_argument("--version", default=None, help="version for the plan's train/evaluate commands")
    parser.add_argument(
        "--train-arg",
        action="append",
        default=[],
        help="extra argument for every plan training command (repeat), e.g. --train-arg=--nproc=2",
    )
    parser.add_argument(
        "--execute",
        action="store_true",
        help="train and evaluate the plan's missing rows (one subprocess a stage) before tabulating",
    )
    parser.add_argument(
        "--results", type=Path, default=None,
        help="--plan study: folder of the per-run result files and tables (default: docs/results/study)",
    )
    parser.add_argument(
        "--tables", default=None,
        help="--plan study: only these tables' jobs, comma-separated (baselines,layers,loss; default all)",
    )
    parser.add_argument(
        "--rows", default=None,
        help="--plan study: only these rows' jobs, comma-separated row names (e.g. parallelnet,mtp,covernet)",
    )
    parser.add_argument(
        "--allow-selection-on-reported-split", action="store_true",
        help="tabulate rows whose checkpoint was chosen on the split they are scored on (a leak)",
    )
    parser.add_argument("--title", default=None, help="table title")
    parser.add_argument(
        "--name", default=None, help="file stem of the outputs (default: the plan name or 'compare')"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("report") / "tables", help="folder for NAME.md and NAME.json"
    )


def _study(args: argparse.Namespace) -> int:
    from launch.experiments.study import StudyOptions, run_study

    return run_study(StudyOptions(
        config=args.config or "study", root=Path(args.root),
        results=Path(args.results or Path("docs") / "results" / "study"), split=args.split or "val",
        dataroot=args.dataroot, version=args.version, train_args=list(args.train_arg), tables=args.tables,
        rows=args.rows, execute=args.execute,
        allow_selection_on_reported_split=args.allow_selection_on_reported_split,
    ))


def _rows(args: argparse.Namespace) -> tuple[str, str, str, list]:
    """(title, file stem, caption, rows) of the table the flags ask for; ``TableError`` when it cannot be
    made."""
    from launch.evaluation.tables import TableError, row_from_folder
    from launch.experiments.plans import plan_table

    if args.plan:
        plan, rows = plan_table(args.plan, args.config or "paper", args.root, args.split or "val",
                                args.dataroot, args.version, args.train_arg, args.execute)
        return args.title or plan.title, args.name or plan.name, plan.caption, rows
    labels = args.labels or []
    if labels and len(labels) != len(args.runs):
        raise TableError(f"{len(labels)} labels for {len(args.runs)} runs")
    rows = [row_from_folder(p, args.split, labels[i] if labels else None) for i, p in enumerate(args.runs)]
    return args.title or "Comparison", args.name or "compare", "", rows


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet compare``: 0 when the table was written, 2 (or a failed stage's exit code)
    with a one-line error."""
    from launch.evaluation.tables import TableError, check_rows, run_lines, to_rich, write_tables

    if not args.runs and not args.plan:
        return fail("compare", "give evaluated run folders or --plan baselines|loss|layers|FILE.toml")
    if args.plan == "study":
        return _study(args)
    try:
        title, name, caption, rows = _rows(args)
        context = check_rows(rows, args.allow_selection_on_reported_split)
    except TableError as err:
        return fail("compare", err, err.code)
    stdout.print(to_rich(title, rows))
    for line in run_lines(rows):
        stdout.print(line, soft_wrap=True, highlight=False)
    md, js = write_tables(args.out, name, title, rows, caption, context)
    stdout.print(f"wrote {md} and {js}")
    return 0
