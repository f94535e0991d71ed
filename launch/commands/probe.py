"""Retrain a ParallelNet run's fusion alone on its frozen branches: is the fusion the limit, or its inputs?

    parallelnet probe --run runs/study/parallelnet-s0                        # fine-tune the run's fusion
    parallelnet probe --run RUN --init fresh --seed 0 --seed 1 --set model.fusion_readout=minade
    parallelnet probe --run RUN --epochs 0 --split train_val                 # the run's own numbers only

What it trains and scores: ``launch.evaluation.probe``; how to read it: docs/model.md ("Is the fusion
under-trained"). Nothing is written to the run folder; ``--out FILE.json`` gets every epoch's record
(atomically).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from data.atomic import atomic_path
from launch.commands.options import add_set_option
from launch.console import fail, stdout
from launch.evaluation.probe import INITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet probe`` options."""
    parser.add_argument("--run", type=Path, required=True, help="a ParallelNet run folder (its best.pt)")
    parser.add_argument("--init", default="checkpoint", choices=INITS,
                        help="start from the run's trained fusion or re-initialise it")
    parser.add_argument("--epochs", type=int, default=10,
                        help="passes over the training split (0: score the run as trained)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (constant)")
    parser.add_argument("--batch-size", type=int, default=32, help="training samples a step")
    parser.add_argument("--seed", type=int, action="append", default=None,
                        help="data order (and fresh weights) seed; repeat for several (none given: 0)")
    parser.add_argument("--train-split", default="", help="\"\": the run's training split")
    parser.add_argument("--split", default="",
                        help="scored split; \"\": the run's selection split (data.val_split)")
    parser.add_argument("--max-train-samples", type=int, default=0, help="> 0: the first rows only")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    add_set_option(parser, "a readout setting (model.fusion_readout, model.fusion_radius), a loss.KEY "
                   "the probe trains with, or with --init fresh a model.fusion_* architecture setting "
                   "(repeat)")
    parser.add_argument("--out", type=Path, default=None, help="write the records to this JSON file")


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet probe``: 0, or 2 with a one-line error."""
    import torch

    from launch.evaluation.probe import ProbeConfig, ProbeError, probe_fusion, result_table

    if args.threads < 0:
        return fail("error", f"--threads {args.threads} must be >= 0 (0: torch's default)")
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = ProbeConfig(args.init, args.epochs, args.lr, args.batch_size, args.seed or [0], args.train_split,
                      args.split, args.max_train_samples, args.device)
    try:
        result = probe_fusion(args.run, cfg, args.overrides)
    except (ProbeError, ValueError, FileNotFoundError, RuntimeError) as e:
        return fail("error", e)
    stdout.print(result_table(result))
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps(result, indent=1) + "\n")
        stdout.print(f"wrote {args.out}")
    return 0
