"""The end-to-end demo (``make demo``): world, training, evaluation, pictures, report.

    parallelnet demo                      # everything, about 25 minutes on a 2-core CPU
    parallelnet demo --preset mini        # a few minutes: the mini world, fewer steps (a smoke run)

Stages, each a ``parallelnet`` command in its own process (so a stage starts clean and fails alone):
build the ``small`` world (``parallelnet world``), train the ``quick`` ParallelNet with the
branch-parallel CPU fallback (``parallelnet train --config quick --nproc 2``), train the ``quick`` MTP
baseline, evaluate both and the devkit's physics baselines (``parallelnet evaluate``), draw the pictures
(``parallelnet visualize``), tabulate (``parallelnet compare``) and write ``report/REPORT.md``. A stage
whose outputs exist is skipped (``--fresh`` redoes everything); each stage's output goes to
``report/logs/<stage>.log`` and its time to the stage table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from data.atomic import atomic_write_text
from launch.evaluate import PAPER_COLUMNS, scalar_metrics

console = Console()

FULL_RASTER = "drivable+lane+ped_crossing+walkway+agents"
# The demo's training budget and model selection (on top of the `quick` preset): a step cap that fits the
# 30-minute budget on 2 CPU cores, and the best checkpoint chosen on the challenge's held-out train_val
# scenes (600 of its agents), not on the val split the report scores.
DEMO_MAX_STEPS = 550
DEMO_TRAIN_SETTINGS = ("data.val_split=train_val", "data.max_val_samples=600", "train.best_metric=minADE_5")

# The paper's nuScenes val numbers (its Table 3), shown next to ours for scale only.
PAPER_TABLE = {
    "MTP": (2.93, 2.93, 0.90, 0.82, 9.23, 0.11),
    "CoverNet": (2.62, 1.92, 0.76, 0.64, 10.03, 0.13),
    "Physics oracle": (3.70, 3.70, 0.88, 0.88, 9.09, 0.12),
    "ParallelNet": (2.36, 1.76, 0.67, 0.60, 9.82, 0.08),
}


@dataclass
class Stage:
    """One step of the demo: a ``parallelnet`` command line and the file whose presence means done."""

    name: str
    argv: list[str]
    done_when: Path | None = None
    seconds: float = 0.0
    status: str = "pending"


@dataclass
class DemoPlan:
    """Folders and settings of one demo run."""

    world: Path
    version: str
    preset: str
    runs: Path
    report: Path
    split: str
    nproc: int
    train_args: list[str] = field(default_factory=list)
    mtp_args: list[str] = field(default_factory=list)
    seed: int = 0


def _cli(*args: str) -> list[str]:
    return ["parallelnet", *args]


def build_stages(p: DemoPlan) -> list[Stage]:
    """The demo's stages in order."""
    common = ["--dataroot", str(p.world), "--version", p.version]
    pn, mtp = p.runs / "parallelnet", p.runs / "mtp"
    cv, po = p.runs / "constant_velocity", p.runs / "physics_oracle"
    figs = p.report / "figures"
    stages = [
        Stage(
            "world",
            _cli("world", "--out", str(p.world), "--preset", p.preset, "--seed", str(p.seed)),
            p.world / "world.json",
        ),
        Stage(
            "train ParallelNet",
            _cli("train", "--config", "quick", "--nproc", str(p.nproc), *common, "--out", str(pn),
                 "--seed", str(p.seed), *p.train_args),
            pn / "best.pt",
        ),
        Stage(
            "train MTP",
            _cli(
                "train",
                "--config",
                "quick",
                *common,
                "--out",
                str(mtp),
                "--seed",
                str(p.seed),
                "--set",
                "model.arch=mtp",
                "--set",
                f'model.branch_layers=["{FULL_RASTER}"]',
                *p.mtp_args,
            ),
            mtp / "best.pt",
        ),
        Stage(
            "evaluate ParallelNet",
            _cli("evaluate", "--run", str(pn), *common, "--split", p.split),
            pn / "eval" / p.split / "summary.json",
        ),
        Stage(
            "evaluate MTP",
            _cli("evaluate", "--run", str(mtp), *common, "--split", p.split),
            mtp / "eval" / p.split / "summary.json",
        ),
        Stage(
            "evaluate constant velocity",
            _cli(
                "evaluate",
                "--baseline",
                "constant_velocity",
                *common,
                "--split",
                p.split,
                "--out",
                str(cv / "eval" / p.split),
            ),
            cv / "eval" / p.split / "summary.json",
        ),
        Stage(
            "evaluate physics oracle",
            _cli(
                "evaluate",
                "--baseline",
                "physics_oracle",
                *common,
                "--split",
                p.split,
                "--out",
                str(po / "eval" / p.split),
            ),
            po / "eval" / p.split / "summary.json",
        ),
        Stage(
            "compare",
            _cli(
                "compare",
                str(pn),
                str(mtp),
                str(po),
                str(cv),
                "--split",
                p.split,
                "--labels",
                "ParallelNet (quick)",
                "MTP (quick)",
                "Physics oracle",
                "Constant velocity",
                "--title",
                f"Demo: quick models on the {p.preset} world",
                "--name",
                "demo",
                "--out",
                str(p.report / "tables"),
            ),
        ),
        Stage(
            "pictures: predictions",
            _cli(
                "visualize",
                "predictions",
                "--run",
                str(pn),
                "--split",
                p.split,
                "--select",
                "turning",
                "--out",
                str(figs / "predictions.png"),
            ),
        ),
        Stage(
            "pictures: MTP predictions",
            _cli(
                "visualize",
                "predictions",
                "--run",
                str(mtp),
                "--split",
                p.split,
                "--select",
                "turning",
                "--out",
                str(figs / "predictions_mtp.png"),
            ),
        ),
        Stage(
            "pictures: fusion",
            _cli("visualize", "fusion", "--run", str(pn), "--split", p.split, "--out",
                 str(figs / "fusion.png")),
        ),
        Stage(
            "pictures: layers",
            _cli(
                "visualize", "layers", "--run", str(pn), "--split", p.split, "--out", str(figs / "layers.png")
            ),
        ),
        Stage(
            "pictures: curves",
            _cli("visualize", "curves", str(pn), str(mtp), "--out", str(figs / "curves.png")),
        ),
        Stage(
            "pictures: map",
            _cli("visualize", "map", *common, "--split", p.split, "--out", str(figs / "map.png")),
        ),
    ]
    return stages


def run_stage(stage: Stage, log_dir: Path) -> int:
    """Run one stage as a subprocess; its output streams to the terminal and to ``log_dir/<stage>.log``."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / (stage.name.replace(":", "").replace(" ", "_") + ".log")
    cmd = [sys.executable, "-m", "launch.cli", *stage.argv[1:]]
    console.rule(f"[bold]{stage.name}[/]")
    console.print(f"[dim]$ {' '.join(shlex.quote(a) for a in stage.argv)}[/]", soft_wrap=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": os.environ.get("COLUMNS", "110")}
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, bufsize=1
        )
        assert proc.stdout is not None
        for line in proc.stdout:
            log.write(line)
            sys.stdout.write("  " + line)
        rc = proc.wait()
    stage.seconds = time.perf_counter() - t0
    stage.status = "ok" if rc == 0 else f"failed ({rc})"
    return rc


def stage_table(stages: list[Stage]) -> Table:
    """Per-stage status and wall time."""
    table = Table(title="demo stages")
    table.add_column("stage")
    table.add_column("status")
    table.add_column("time", justify="right")
    for s in stages:
        color = {"ok": "green", "skipped (done)": "cyan", "pending": "dim"}.get(s.status, "red")
        table.add_row(s.name, f"[{color}]{s.status}[/]", f"{s.seconds:.0f} s" if s.seconds else "")
    table.add_row("[bold]total[/]", "", f"[bold]{sum(s.seconds for s in stages):.0f} s[/]")
    return table


# --------------------------------------------------------------------------------------------------
# The report
# --------------------------------------------------------------------------------------------------


def _summary(run_dir: Path, split: str) -> dict[str, Any] | None:
    path = run_dir / "eval" / split / "summary.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _world_line(world: Path) -> str:
    info_path = world / "world.json"
    if not info_path.is_file():
        return f"`{world}`"
    info = json.loads(info_path.read_text())
    args = info.get("arguments", {})
    splits = info.get("splits", {})
    text = (
        f"`{world}` (preset `{args.get('preset', '?')}`, seed {args.get('seed', '?')}, SUMO "
        f"{info.get('sumo_version', '?')}"
    )
    if splits:
        text += "; " + ", ".join(
            f"{k}: {v.get('scenes', '?')} scenes / {v.get('challenge_agents', '?')} challenge agents"
            for k, v in splits.items()
        )
    return text + ")"


def goal_check(pn: dict[str, float] | None, cv: dict[str, float] | None) -> tuple[bool | None, str]:
    """The demo's goal: ParallelNet beats constant velocity on minADE5 and MissRateTop5."""
    if pn is None or cv is None:
        return None, "not available (a stage failed)"
    a = pn["MinADEK_5"] < cv["MinADEK_5"]
    b = pn["MissRateTopK_2_5"] < cv["MissRateTopK_2_5"]
    text = (
        f"minADE5 {pn['MinADEK_5']:.3f} vs {cv['MinADEK_5']:.3f} ({'better' if a else 'NOT better'}), "
        f"MissRateTop5 {pn['MissRateTopK_2_5']:.3f} vs {cv['MissRateTopK_2_5']:.3f} "
        f"({'better' if b else 'NOT better'})"
    )
    return a and b, text


def prediction_shape(run_dir: Path, split: str, k: int = 5) -> dict[str, float] | None:
    """Mode spread (``data.metrics.mode_spread`` of the ``k`` most probable modes, m) and roughness (mean
    norm of the second difference of each mode's 12 points, m) of a run's submission; both are unchanged
    by the global frame the submission is written in. None without a submission."""
    import numpy as np

    from data.metrics import mode_spread, roughness

    path = run_dir / "eval" / split / "submission.json"
    if not path.is_file():
        return None
    sub = json.loads(path.read_text())
    traj = np.asarray([x["prediction"] for x in sub], dtype=np.float64)  # [B, K, 12, 2]
    probs = np.asarray([x["probabilities"] for x in sub], dtype=np.float64)  # [B, K]
    return {"spread": mode_spread(traj, probs, k), "roughness": roughness(traj, from_origin=False)}


def _steps(p: DemoPlan) -> int | None:
    """Training steps of the demo's ParallelNet run (its metrics log), None when there is none."""
    log = p.runs / "parallelnet" / "metrics.jsonl"
    if not log.is_file():
        return None
    steps = [json.loads(x).get("step", 0) for x in log.read_text().splitlines() if x.strip()]
    return max(steps, default=0) or None


def versus_mtp(pn: dict[str, float] | None, mtp: dict[str, float] | None,
               shapes: dict[str, dict[str, float] | None], steps: int | None) -> str:
    """One paragraph: ParallelNet against MTP at the demo's budget, as ratios (the paper's are 0.81x
    minADE5 and 0.74x MissRateTop5 on nuScenes), with both models' mode spread and roughness."""
    if pn is None or mtp is None:
        return "ParallelNet vs MTP: not available (a stage failed)."
    budget = f"{steps} training steps each" if steps else "the demo's budget"
    parts = []
    columns = (("MinADEK_5", "minADE5"), ("MissRateTopK_2_5", "MissRateTop5"), ("MinFDEK_1", "minFDE1"),
               ("OffRoadRate", "OffRoadRate"))
    for key, name in columns:
        a, b = pn[key], mtp[key]
        parts.append(f"{name} {a:.3f} vs {b:.3f} ({a / b:.2f}x)" if b else f"{name} {a:.3f} vs {b:.3f}")
    text = f"**ParallelNet vs MTP at {budget}**: " + ", ".join(parts) + " (lower is better)."
    sp, sm = shapes.get("ParallelNet (quick)"), shapes.get("MTP (quick)")
    if sp and sm:
        text += (f" Mode spread (mean pairwise distance of the 5 most probable modes' end points): "
                 f"{sp['spread']:.1f} m vs {sm['spread']:.1f} m; roughness (mean norm of a mode's second "
                 f"difference; a zig-zag reads high) {sp['roughness']:.2f} m vs {sm['roughness']:.2f} m.")
    return text + (" The paper's ParallelNet reaches 0.81x MTP's minADE5 and 0.74x its MissRateTop5 on "
                   "nuScenes after full training; at this budget the comparison says little about that.")


def write_report(p: DemoPlan, stages: list[Stage], total_s: float) -> Path:
    """``report/REPORT.md``: what ran, the table, the goal, the pictures, what the numbers mean."""
    split = p.split
    runs = {
        "ParallelNet (quick)": p.runs / "parallelnet",
        "MTP (quick)": p.runs / "mtp",
        "Physics oracle": p.runs / "physics_oracle",
        "Constant velocity": p.runs / "constant_velocity",
    }
    summaries = {k: _summary(v, split) for k, v in runs.items()}
    metrics = {k: scalar_metrics(s["metrics"]) if s else None for k, s in summaries.items()}
    ok, goal_text = goal_check(metrics["ParallelNet (quick)"], metrics["Constant velocity"])
    tables_md = p.report / "tables" / "demo.md"
    lines = ["# ParallelNet demo report", ""]
    lines += [
        f"Generated by `parallelnet demo` on {time.strftime('%Y-%m-%d %H:%M %Z')}; machine: "
        f"{platform.machine()} CPU, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{platform.system()}. Total wall time {total_s / 60:.1f} min.",
        "",
    ]
    lines += [
        "## What ran",
        "",
        f"- World: {_world_line(p.world)}, version `{p.version}`, evaluated split `{split}`.",
    ]
    for k in ("ParallelNet (quick)", "MTP (quick)"):
        s = summaries[k]
        if s:
            t = s.get("timing") or {}
            lines.append(
                f"- {k}: run `{s['run']}`, {s['num_modes']} modes, branches "
                f"{', '.join(f'`{b}`' for b in s.get('branch_layers', []))}; inference "
                f"{t.get('ms_per_scene', float('nan')):.2f} ms/scene at batch "
                f"{t.get('batch_size', '?')} "
                f"({t.get('threads', '?')} threads, {t.get('device', 'cpu')}; model forward only)."
            )
    lines += [
        "",
        "Stages (each one `parallelnet` command in its own process):",
        "",
        "| stage | status | time | command |",
        "|---|---|---|---|",
    ]
    for s in stages:
        cmd = " ".join(shlex.quote(a) for a in s.argv)
        lines.append(f"| {s.name} | {s.status} | {s.seconds:.0f} s | `{cmd}` |")
    lines += ["", "## Results (nuScenes devkit `compute_metrics`, `predict_2020_icra` config)", ""]
    if tables_md.is_file():
        lines += [tables_md.read_text().replace("### ", "#### "), ""]
    else:
        lines += ["(the comparison table was not written: see the stage table)", ""]
    lines += [
        f"**Demo goal** (ParallelNet beats constant velocity on minADE5 and MissRateTop5): "
        f"{'met' if ok else ('NOT met' if ok is False else 'unknown')}: {goal_text}.",
        "",
    ]
    shapes = {k: prediction_shape(runs[k], split) for k in ("ParallelNet (quick)", "MTP (quick)")}
    lines += [versus_mtp(metrics["ParallelNet (quick)"], metrics["MTP (quick)"], shapes, _steps(p)), ""]
    lines += [
        "For scale only, the paper's numbers on real nuScenes val (its Table 3, challenge leaderboard):",
        "",
        "| Method | " + " | ".join(h for h, _ in PAPER_COLUMNS) + " |",
        "|" + "---|" * (len(PAPER_COLUMNS) + 1),
    ]
    for name, vals in PAPER_TABLE.items():
        lines.append(f"| {name} (paper, nuScenes) | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    lines += [
        "",
        "## What these numbers mean, and what they do not",
        "",
        "- They are the official devkit metrics (minADE_k / minFDE_k: metres, best of the k most "
        "probable modes; MissRateTopK: fraction of agents whose k most probable modes all stray "
        ">= 2 m from the ground truth at some step; OffRoadRate: fraction of modes leaving the "
        "drivable area) computed on the submission file in `runs/*/eval/*/submission.json`, which the "
        "devkit's own `python -m nuscenes.eval.prediction.compute_metrics` scores to the same values "
        "(OffRoadRate here through the memory-lean variant tested equal to the devkit's class).",
        "- They are **not nuScenes results**. The data is a SUMO-simulated city written in the "
        "nuScenes format: simulated drivers follow lanes and signals far more regularly than real "
        "ones, the maps are generated networks, and the split is small. Do not put these numbers "
        "next to leaderboard entries; the paper's table above is there for scale only.",
        "- The models are the `quick` preset (small rasters, MobileNetV2 at width 0.25, minutes of "
        "CPU training), not the paper's configuration; the ranking between ParallelNet and MTP at "
        "this budget says little about the ranking at the paper's budget. The physics oracle "
        "picks its kinematic model with the ground truth: it is an upper bound for one-mode physics, "
        "not a fair competitor.",
        "- The inference timing is the model's forward pass on this CPU at batch 100, rasterization "
        "excluded; the paper's 5.4 ms/scene is on a V100 GPU.",
        "- What they do show: the whole pipeline (world -> rasters -> branch-parallel training -> "
        "challenge submission -> devkit scores) runs end to end on a fresh clone"
        + (
            ", and a ParallelNet trained for minutes on a CPU predicts multi-modal futures that beat "
            "constant velocity on minADE5 and MissRateTop5 on this world."
            if ok
            else "; this run did not reach the demo goal (see above), so it shows no more than that."
        ),
        "",
    ]
    figs = p.report / "figures"
    pictures = [
        (
            "predictions.png",
            "ParallelNet: validation samples (figure 7 style): drivable+lane raster, "
            "agent (red), ground truth (black), top-5 modes (orange, opacity by probability); half the "
            "panels are the most-turning agents",
        ),
        ("predictions_mtp.png", "MTP baseline on the same samples"),
        (
            "fusion.png",
            "What the fusion does: per row one agent, the fused modes (left) beside each branch's own "
            "top-5 hypotheses over that branch's input, each panel with its minADE5",
        ),
        (
            "layers.png",
            "Layer inputs of one sample: the five base layers and the four branch inputs (figure 3)",
        ),
        ("curves.png", "Training curves from metrics.jsonl"),
        ("map.png", "The world map of the evaluated split with agent tracks"),
    ]
    lines += ["## Pictures", ""]
    for name, caption in pictures:
        if (figs / name).is_file():
            lines += [f"![{name}](figures/{name})", "", f"*{caption}.*", ""]
    lines += ["## Reproduce", "", "```", "make demo", "# or stage by stage:"]
    lines += [" ".join(shlex.quote(a) for a in s.argv) for s in stages]
    lines += ["```", ""]
    p.report.mkdir(parents=True, exist_ok=True)
    out = p.report / "REPORT.md"
    atomic_write_text(out, "\n".join(lines))
    return out


# --------------------------------------------------------------------------------------------------
# Command
# --------------------------------------------------------------------------------------------------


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
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        dest="overrides",
        help="extra config override for both trainings (repeat)",
    )
    parser.add_argument("--fresh", action="store_true", help="redo every stage, even those already done")


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet demo``."""
    version = "v1.0-mini" if args.preset == "mini" else "v1.0-trainval"
    split = "mini_val" if args.preset == "mini" else "val"
    world = args.world or Path("worlds") / args.preset
    train_args: list[str] = ["--max-steps", str(args.max_steps)] if args.max_steps else []
    if args.preset != "mini":  # the mini world has no train_val scenes of its own to select on
        for o in DEMO_TRAIN_SETTINGS:
            train_args += ["--set", o]
    if args.epochs is not None:
        train_args += ["--epochs", str(args.epochs)]
    for o in args.overrides:
        train_args += ["--set", o]
    plan = DemoPlan(
        world=world,
        version=version,
        preset=args.preset,
        runs=args.runs,
        report=args.report,
        split=split,
        nproc=args.nproc,
        train_args=train_args,
        mtp_args=list(train_args),
        seed=args.seed,
    )
    stages = build_stages(plan)
    if args.fresh:
        for path in (plan.runs, plan.report / "figures", plan.report / "tables"):
            shutil.rmtree(path, ignore_errors=True)
        stages[0].argv.append("--force")
    t_start = time.perf_counter()
    failed = None
    for stage in stages:
        if stage.done_when is not None and stage.done_when.exists() and not args.fresh:
            stage.status = "skipped (done)"
            console.print(f"[cyan]{stage.name}: done already ({stage.done_when}); skipped[/]")
            continue
        # a failed training leaves no model to evaluate; later independent stages still run
        deps = {
            "evaluate ParallelNet": "train ParallelNet",
            "evaluate MTP": "train MTP",
            "pictures: predictions": "evaluate ParallelNet",
            "pictures: MTP predictions": "evaluate MTP",
            "pictures: layers": "train ParallelNet",
            "pictures: curves": "train ParallelNet",
        }
        dep = deps.get(stage.name)
        if stages[0].status.startswith("failed") or (
            dep and next(s for s in stages if s.name == dep).status.startswith(("failed", "not run"))
        ):
            stage.status = "not run (dependency failed)"
            continue
        rc = run_stage(stage, plan.report / "logs")
        if rc != 0:
            failed = failed or stage.name
            console.print(f"[bold red]{stage.name} failed (exit {rc}); log: {plan.report / 'logs'}[/]")
    total = time.perf_counter() - t_start
    report = write_report(plan, stages, total)
    console.print(stage_table(stages))
    console.print(f"[bold]report: {report.resolve()}[/]")
    if failed:
        console.print(f"[bold red]the demo is incomplete: {failed} failed[/]")
        return 1
    return 0
