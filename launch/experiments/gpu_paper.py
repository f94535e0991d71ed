"""ParallelNet and MTP at the ``paper`` config on one GPU within a fixed time (launch/gpu_paper.sh).

    python -m launch.experiments.gpu_paper --dry-run           # the plan and its time estimate; runs nothing
    python -m launch.experiments.gpu_paper --out OUT --scratch /tmp/gpu-paper   # on a GPU machine

Steps: the small world (reused, or built with SUMO where it runs), its 300 px raster cache (train,
train_val, val), a 20-step probe of each model that measures its training rate on this GPU, the trainings
(paper config: 4 branches, width 1.0, 12 modes, batch 100, Adam 1e-4, bf16; checkpoint chosen on
``train_val``) with as many of the paper's 20 epochs as the measured rates fit in the budget (the
record says how many and why), each training also capped at the optimizer steps that the time left
allows (``train.max_steps``: start-up, validation and checkpoints counted), then both evaluated on
``val``. The cache and the run folders (checkpoints: gigabytes) go to ``--scratch``; ``OUT`` receives
only small JSON, written as each stage ends: ``plan.json``, ``paper-<model>.json`` (the evaluation
summary with the training's epochs, step budget, wall time and measured rate) and ``gpu_paper.json``.
The probes' rates include data loading (real cached rasters through the loader), unlike ``bench``.

The time estimate of the dry run uses the measured CPU rate of the paper config (committed under
``docs/results/bench/``, 0.8-1.4 samples/s on the 2-core machine) and the expected GPU rate (the goal,
``EXPECTED_GPU_RATE`` samples/s for ParallelNet, ``MTP_SPEEDUP`` x that for MTP's one backbone).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rich.table import Table

from data.atomic import atomic_write_json
from launch.console import stdout
from launch.experiments.plans import FULL_RASTER_OVERRIDE, run_cli
from launch.runs import find_summary, metrics_file, records

EXPECTED_GPU_RATE = 1000.0  # samples/s of ParallelNet's paper config on one H100 (the goal; gpu_check.sh)
MTP_SPEEDUP = 3.0  # MTP runs one backbone where ParallelNet runs four
CPU_RATE = 1.4  # samples/s of the paper config on the 2-core CPU (README "Performance", 2 threads)
PAPER_EPOCHS = 20
PROBE_STEPS = 20
MODELS = {"parallelnet": [], "mtp": ["model.arch=mtp", FULL_RASTER_OVERRIDE]}
COMMON = ["data.val_split=train_val", "train.best_metric=minADE_5", "gpu.autocast=bf16",
          "train.progress=false", "train.device=cuda", "data.num_workers=8"]


@dataclass
class Plan:
    """What the call will do and how long each part is expected to take (seconds)."""

    world: str
    version: str
    train_samples: int
    budget_s: float
    setup_s: float = 120.0  # world, index and 300 px cache
    probe_s: float = 60.0  # the two 20-step probes
    eval_s: float = 90.0  # both evaluations on val
    startup_s: float = 15.0  # a training process: start, model, loaders, the final checkpoint
    epoch_overhead_s: float = 3.0  # a training epoch's validation on train_val and its last.pt
    batch: int = 100  # the paper config's batch_size
    rates: dict[str, float] = field(default_factory=dict)  # samples/s (expected, or measured by the probes)
    epochs: dict[str, int] = field(default_factory=dict)

    def fit_epochs(self, left_s: float | None = None) -> None:
        """As many of the paper's epochs as fit in ``left_s`` seconds of training (default: the budget
        less setup, probes and evaluation), at the same count for both models, at most ``PAPER_EPOCHS``,
        at least 1."""
        if left_s is None:
            left_s = self.budget_s - self.setup_s - self.probe_s - self.eval_s
        left_s -= self.startup_s * len(self.rates)
        per_epoch = sum(self.train_samples / r + self.epoch_overhead_s for r in self.rates.values())
        self.epochs = dict.fromkeys(self.rates, max(1, min(PAPER_EPOCHS, math.floor(left_s / per_epoch))))

    def train_s(self, model: str) -> float:
        """Seconds of ``model``'s planned training: its steps, start-up, validation and checkpoints."""
        return (self.epochs[model] * (self.train_samples / self.rates[model] + self.epoch_overhead_s)
                + self.startup_s)

    def step_budget(self, model: str, seconds: float) -> int:
        """Optimizer steps of ``model`` that fit ``seconds`` of its training (start-up, validation and
        checkpoints taken out), at least 1."""
        steps_s = seconds - self.startup_s - self.epochs[model] * self.epoch_overhead_s
        return max(1, math.floor(steps_s * self.rates[model] / self.batch))


def count_train_samples(world: Path, version: str) -> int:
    """Training agents of ``world``'s ``train`` split (the devkit's challenge split file)."""
    from data.nuscenes_io import split_tokens

    return len(split_tokens("train", world))


def plan_for(args: argparse.Namespace) -> Plan:
    world = Path(args.world)
    n = count_train_samples(world, args.version) if (world / args.version).is_dir() else args.train_samples
    plan = Plan(str(world), args.version, n, args.budget_s,
                rates={"parallelnet": EXPECTED_GPU_RATE, "mtp": EXPECTED_GPU_RATE * MTP_SPEEDUP})
    plan.fit_epochs()
    return plan


def print_plan(plan: Plan) -> None:
    table = Table(title=f"paper config on one GPU: {plan.train_samples} training samples, "
                        f"budget {plan.budget_s:.0f} s")
    for col in ("step", "what", "expected s"):
        table.add_column(col)
    table.add_row("setup", f"world {plan.world}, index, 300 px cache (train, train_val, val)",
                  f"{plan.setup_s:.0f}")
    table.add_row("probe", f"{PROBE_STEPS} steps of each model: the rates the epochs are fitted to",
                  f"{plan.probe_s:.0f}")
    for m, rate in plan.rates.items():
        cpu_rate = CPU_RATE * (1 if m == "parallelnet" else MTP_SPEEDUP)
        cpu_h = PAPER_EPOCHS * plan.train_samples / cpu_rate / 3600
        table.add_row(f"train {m}", f"{plan.epochs[m]} of {PAPER_EPOCHS} epochs at {rate:.0f} samples/s "
                      f"(the paper's 20 epochs: {cpu_h:.0f} h on the 2-core CPU)", f"{plan.train_s(m):.0f}")
    table.add_row("evaluate", "both on val (devkit metrics)", f"{plan.eval_s:.0f}")
    total = plan.setup_s + plan.probe_s + plan.eval_s + sum(plan.train_s(m) for m in plan.rates)
    table.add_row("total", "", f"{total:.0f}")
    stdout.print(table)


def measured_rate(run: Path) -> float:
    """Median training samples/s of a run's log records after the first (warm-up) one."""
    rates = [r["samples_per_s"] for r in records(run) if r.get("kind") == "train"][1:]
    if not rates:
        raise RuntimeError(f"{metrics_file(run)} holds no training record to measure the rate from")
    return statistics.median(rates)


def _train(world: str, version: str, out: Path, model: str, cache: Path, extra: list[str]) -> int:
    sets = [*COMMON, f"data.cache={json.dumps(str(cache))}", *MODELS[model]]
    return run_cli(["parallelnet", "train", "--config", "paper", "--dataroot", world, "--version", version,
                    "--out", str(out), *(x for s in sets for x in ("--set", s)), *extra])


def _train_and_score(args: argparse.Namespace, plan: Plan, m: str, cache: Path, runs: Path,
                     seconds: float) -> dict[str, Any] | None:
    """Train ``m`` within ``seconds`` (epochs and a step budget), evaluate it on val; -> its record."""
    run_dir, steps = runs / m, plan.step_budget(m, seconds)
    start = time.monotonic()
    if _train(plan.world, plan.version, run_dir, m, cache,
              ["--epochs", str(plan.epochs[m]), "--set", f"train.max_steps={steps}"]) != 0:
        return None
    train_s = time.monotonic() - start
    if run_cli(["parallelnet", "evaluate", "--run", str(run_dir), "--dataroot", plan.world, "--version",
                plan.version, "--split", "val"]) != 0:
        return None
    summary = json.loads(find_summary(run_dir, "val").read_text())
    e = plan.epochs[m]
    why = (f"{e} of {PAPER_EPOCHS} epochs fit the {args.budget_s:.0f} s budget at the measured rates"
           if e < PAPER_EPOCHS else "all epochs fit") + f"; at most {steps} steps in the {seconds:.0f} s left"
    return {**summary, "epochs": e, "paper_epochs": PAPER_EPOCHS, "max_steps": steps, "train_s": train_s,
            "probe_samples_per_s": plan.rates[m], "why_epochs": why,
            "rates_include": "data loading (cached rasters through the loader), bf16"}


def run(args: argparse.Namespace) -> int:
    plan = plan_for(args)
    out, scratch = Path(args.out), Path(args.scratch)
    out.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {"plan": asdict(plan), "started": time.strftime("%Y-%m-%d %H:%M"), "models": {},
                              "scratch": str(scratch)}
    cache, runs = scratch / "cache", scratch / "runs"  # gigabytes: never under the results folder
    t0 = time.monotonic()
    if run_cli(["parallelnet", "rasterize", "--config", "paper", "--dataroot", plan.world, "--version",
                plan.version, "--cache", str(cache), "--split", "train", "--split", "train_val", "--split",
                "val", "--workers", str(args.workers), "--quiet"]) != 0:
        return 1
    record["setup_s"] = time.monotonic() - t0
    for m in MODELS:  # the probes: the rate of this GPU, data loading included
        if _train(plan.world, plan.version, runs / f"probe-{m}", m, cache,
                  ["--max-steps", str(PROBE_STEPS), "--set", "train.log_every=2"]) != 0:
            return 1
        plan.rates[m] = measured_rate(runs / f"probe-{m}")
    plan.fit_epochs(plan.budget_s - (time.monotonic() - t0) - plan.eval_s)  # fitted to the measured rates
    record["plan_measured"] = asdict(plan)
    atomic_write_json(out / "plan.json", record, indent=2)
    todo = list(MODELS)
    for i, m in enumerate(todo):
        left = plan.budget_s - (time.monotonic() - t0) - plan.eval_s * (len(todo) - i) / len(todo)
        share = plan.train_s(m) / sum(plan.train_s(x) for x in todo[i:])  # the time left, as planned
        result = _train_and_score(args, plan, m, cache, runs, left * share)
        if result is None:
            return 1
        atomic_write_json(out / f"paper-{m}.json", result, indent=2)
        record["models"][m] = {k: result[k] for k in ("epochs", "max_steps", "train_s", "probe_samples_per_s",
                                                      "why_epochs")}
    record["total_s"] = time.monotonic() - t0
    atomic_write_json(out / "gpu_paper.json", record, indent=2)
    stdout.print(f"gpu_paper: results in {out} ({record['total_s']:.0f} s; cache and runs in {scratch})")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gpu_paper", description=__doc__.strip().splitlines()[0])
    p.add_argument("--dry-run", action="store_true", help="print the plan and its time estimate only")
    p.add_argument("--world", default="worlds/small", help="the small world's dataroot (carried or built)")
    p.add_argument("--version", default="v1.0-trainval")
    p.add_argument("--out", default="report/gpu-paper", help="the results: small JSON files only")
    p.add_argument("--scratch", default="/tmp/parallelnet-gpu-paper",
                   help="the raster cache and the run folders (checkpoints): not carried back")
    p.add_argument("--budget-s", type=float, default=480.0, help="wall seconds the whole call may take")
    p.add_argument("--workers", type=int, default=16, help="processes that rasterize the cache")
    p.add_argument("--train-samples", type=int, default=12672,
                   help="training samples --dry-run assumes without the world (the seed-0 small world)")
    args = p.parse_args(argv)
    if args.dry_run:
        print_plan(plan_for(args))
        return 0
    import torch

    if not torch.cuda.is_available():
        print("gpu_paper: no CUDA device is visible; run it on a GPU machine (--dry-run shows the plan)",
              file=sys.stderr)
        return 2
    if not (Path(args.world) / args.version).is_dir():
        print(f"gpu_paper: {args.world} holds no {args.version}; build it with `parallelnet world --out "
              f"{args.world} --preset small` (SUMO) or copy it to the node", file=sys.stderr)
        return 2
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
