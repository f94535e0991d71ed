"""Benchmarks: training strong scaling, inference latency, rasterization and the loss.

    parallelnet bench train [--quick]     # or: python launch/bench.py train
    parallelnet bench infer [--quick]
    parallelnet bench raster --dataroot worlds/mini
    parallelnet bench loss
    parallelnet bench memory-format       # what gpu.channels_last=auto measures, per image size
    parallelnet bench plan --gpus 64 --from report/bench/train.json   # layouts to 64 GPUs, validated
    parallelnet bench scaling --out docs/results/bench   # trace + efficiency + plan (about 5 minutes idle)
    parallelnet bench all --dataroot worlds/mini --quick   # every benchmark, a step or two of each

Each benchmark prints a table and writes JSON (and a PNG plot) under ``--out``. Timings on a shared
machine are noisy: every table shows the spread over repeats, and the JSON records the machine, its
load average and the date. A benchmark that cannot measure a figure it reports (``BenchmarkError``: nothing
timed, or the two implementations it compares disagree) fails with one line saying why and exit code 1;
``bench all`` runs every benchmark but ``plan`` and ``scaling`` (which read or rerun ``train``; the raster
one needs ``--dataroot``: without it nothing runs, exit 2).
"""

from __future__ import annotations

import argparse
import importlib
from typing import Any

from launch.console import fail, stderr

# name -> (module, runner function, help)
BENCHMARKS: dict[str, tuple[str, str, str]] = {
    "train": (
        "launch.benchmarks.train",
        "run_train_benchmark",
        "training samples/s: single process, DDP, branch-parallel (m = 1, 2, 4), hybrid",
    ),
    "infer": (
        "launch.benchmarks.infer",
        "run_infer_benchmark",
        "per-scene inference latency at batch 100: ParallelNet, branch-parallel, devkit MTP",
    ),
    "raster": ("launch.benchmarks.raster", "run_raster_command", "our rasterizer vs the devkit's"),
    "loss": ("launch.benchmarks.loss", "run_loss_benchmark", "the vectorised loss vs the devkit's"),
    "plan": (
        "launch.benchmarks.plan",
        "run_plan_command",
        "predicted samples/s of every layout at W = 1..--gpus from measured costs (--from train.json)",
    ),
    "scaling": (
        "launch.benchmarks.report",
        "run_scaling_report",
        "the README's scaling figures in one run: trace, efficiency against capacity and bound, plan",
    ),
    "memory-format": (
        "launch.benchmarks.memory_format",
        "run_memory_format_benchmark",
        "channels_last vs contiguous per image size (what gpu.channels_last=auto measures)",
    ),
}
NOT_IN_ALL = ("plan", "scaling")  # they read (plan) or rerun (scaling) the train benchmark


def _add_sub(sub: Any, name: str) -> None:
    module, _, help_text = BENCHMARKS[name]
    p = sub.add_parser(name, help=help_text, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _common(p)
    importlib.import_module(module).add_arguments(p)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a step or two of everything (for tests), tiny sizes")
    p.add_argument("--out", default="report/bench", help="folder for the JSON and PNG results")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCHMARK")
    for name in BENCHMARKS:
        _add_sub(sub, name)
    p = sub.add_parser("all", help="every benchmark in turn (needs --dataroot for the raster one)")
    _common(p)
    p.add_argument("--dataroot", default=None, help="nuScenes dataroot for the raster benchmark (required)")
    p.add_argument("--version", default=None, help="version folder for the raster benchmark")


def _run_one(name: str, args: argparse.Namespace) -> Any:
    module, func, _ = BENCHMARKS[name]
    mod = importlib.import_module(module)
    return getattr(mod, func)(args)


def _sub_args(name: str, args: argparse.Namespace) -> argparse.Namespace:
    """The namespace ``bench NAME`` would get from the options that ``bench all`` was given."""
    parser = argparse.ArgumentParser(prog=f"bench {name}")
    sub = parser.add_subparsers(dest="bench")
    _add_sub(sub, name)
    argv = [name, "--out", args.out] + (["--quick"] if args.quick else [])
    if name == "raster":
        argv += ["--dataroot", args.dataroot] + (["--version", args.version] if args.version else [])
    return parser.parse_args(argv)


def _run_all(args: argparse.Namespace) -> int:
    """``bench all``: every benchmark, each failure reported; -> 1 when any failed."""
    failed = []
    for name in (n for n in BENCHMARKS if n not in NOT_IN_ALL):
        try:
            _run_one(name, _sub_args(name, args))
        except Exception as e:  # report every benchmark, then fail
            fail(f"bench {name} failed", f"{type(e).__name__}: {e}", 1)
            failed.append(name)
    if failed:
        return fail("failed", ", ".join(failed), 1)
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet bench``: 0, 1 when a benchmark could not measure what it reports, 2 for a
    command line that runs nothing."""
    from launch.benchmarks import BenchmarkError

    if args.bench is None:
        stderr.print(f"choose a benchmark: {', '.join(list(BENCHMARKS) + ['all'])} (see --help)")
        return 2
    if args.bench != "all":
        try:
            _run_one(args.bench, args)
        except BenchmarkError as e:
            return fail("error", f"bench {args.bench}: {e}", 1)
        return 0
    if not args.dataroot:
        return fail("error", "bench all runs every benchmark, and the raster one needs a dataroot: give "
                    "--dataroot (e.g. worlds/mini), or run the others one by one (bench train, infer, loss); "
                    "nothing was run")
    return _run_all(args)


def main(argv: list[str] | None = None) -> int:
    """``python launch/bench.py ...``: the same as ``parallelnet bench ...``."""
    parser = argparse.ArgumentParser(prog="bench", description=(__doc__ or "").strip().splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))
