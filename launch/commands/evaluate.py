"""Write a prediction-challenge submission for a run (or a physics baseline); score it with the devkit.

    parallelnet evaluate --run runs/quick --split val
    parallelnet evaluate --run runs/quick --split val --nproc 2          # branch-parallel inference
    parallelnet evaluate --baseline constant_velocity --dataroot worlds/small --version v1.0-trainval

Outputs, in ``RUN/eval/<split>/``: ``submission.json``, ``metrics.json`` (the devkit's flattened names) and
``summary.json``; the devkit's own command line scores the submission to the same numbers::

    python -m nuscenes.eval.prediction.compute_metrics --version V --data_root D \
        --submission_path RUN/eval/val/submission.json
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from data.physics_baselines import BASELINES
from launch.console import fail, stdout
from launch.evaluation.evaluate import INFERENCE_OVERRIDES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet evaluate`` options."""
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--run", type=Path, help="run folder written by `parallelnet train` (config.toml, best.pt)"
    )
    what.add_argument(
        "--baseline",
        choices=BASELINES,
        help="score the devkit's physics model instead of a run (needs --dataroot/--version)",
    )
    parser.add_argument(
        "--split", default=None, help="challenge split to predict (default: mini_val for v1.0-mini, else val)"
    )
    parser.add_argument("--dataroot", default=None, help="nuScenes dataroot (default: the run's)")
    parser.add_argument(
        "--version", default=None, help="nuScenes version, e.g. v1.0-trainval (default: the run's)"
    )
    parser.add_argument(
        "--checkpoint", default="best", choices=("best", "last"), help="which checkpoint to load"
    )
    parser.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="processes for branch-parallel inference (parallel_backbones.runner); 1 = in-process",
    )
    parser.add_argument("--batch-size", type=int, default=100, help="inference batch size")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers for rasterization")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for submission.json, metrics.json, summary.json "
        "(default: RUN/eval/SPLIT; for --baseline: runs/BASELINE/eval/SPLIT)",
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the batch-100 inference timing")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="score the run's weights with another readout (repeat): only "
        + ", ".join(INFERENCE_OVERRIDES) + "; results go to RUN/eval/SPLIT+KEY=VALUE unless --out",
    )


def _evaluate(args: argparse.Namespace) -> tuple[Any, str]:
    """The evaluation the flags ask for; -> (its result, its table's row label)."""
    from launch.evaluation import EvaluationError
    from launch.evaluation.evaluate import evaluate_baseline, evaluate_run

    for flag, value, low in (("--batch-size", args.batch_size, 1), ("--workers", args.workers, 0),
                             ("--nproc", args.nproc, 1)):
        if value < low:
            raise EvaluationError(f"{flag} must be >= {low}; got {value}")
    if args.baseline:
        if not (args.dataroot and args.version):
            raise EvaluationError(
                "--baseline needs --dataroot and --version (there is no run to read them from)"
            )
        result = evaluate_baseline(args.baseline, args.dataroot, args.version, args.split, args.out)
        return result, args.baseline
    result = evaluate_run(args.run, args.split, args.dataroot, args.version, which=args.checkpoint,
                          nproc=args.nproc, batch_size=args.batch_size, num_workers=args.workers,
                          out_dir=args.out, timing=not args.no_timing, overrides=args.set)
    return result, str(args.run)


def _print(result: Any, label: str) -> None:
    from launch.evaluation.tables import full_metrics_table, metrics_table

    s = result.summary
    title = f"{s['split']} of {s['dataroot']} ({s['version']}), {s['num_predictions']} agents"
    stdout.print(metrics_table({label: result.metrics}, title))
    stdout.print(full_metrics_table(result.metrics, "all devkit metrics (predict_2020_icra)"))
    if s.get("timing"):
        t = s["timing"]
        stdout.print(
            f"inference: {t['ms_per_scene']:.2f} ms/scene at batch {t['batch_size']} "
            f"(median of {t['repeats']}, range {t['spread_ms_per_scene'][0]:.2f}-"
            f"{t['spread_ms_per_scene'][1]:.2f}; model forward only, {t['device']}, "
            f"{t['threads']} threads; the paper: 5.4 ms on a V100)"
        )
    if s.get("timing_branch_parallel"):
        t = s["timing_branch_parallel"]
        stdout.print(
            f"branch-parallel inference: {t['ms_per_scene']:.2f} ms/scene at batch "
            f"{t['batch_size']} ({t['device']}, {t['threads']} thread(s) a rank)"
        )
    stdout.print(f"wrote {result.out_dir}/{{submission,metrics,summary}}.json")
    stdout.print(f"devkit check: {s['devkit_command']}", soft_wrap=True)  # one line, to paste


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet evaluate``: 0 when scored, 2 with a one-line error (on stderr)."""
    from data.submission import SubmissionError
    from launch.evaluation import EvaluationError
    from launch.runs import RunFolderError
    from parallel_backbones.distributed import DistributedRunError

    try:
        result, label = _evaluate(args)
    except DistributedRunError as err:  # a rank's error with its fix, as one process would print it
        cause = err.cause if isinstance(err.cause, (ValueError, LookupError, FileNotFoundError)) else err
        return fail("evaluate", cause)
    except (EvaluationError, RunFolderError, SubmissionError, ValueError, LookupError,
            FileNotFoundError) as err:  # CacheError, DatarootError, CheckpointError and friends carry the fix
        return fail("evaluate", err)
    _print(result, label)
    return 0
