"""The end-to-end demo (``make demo``): world, training, evaluation, pictures, tables, report.

    stages, seconds, failed = run_stages(demo_plan("mini", ...))   # then demo_report.write_report

Stages, each a ``parallelnet`` command in its own process (so a stage starts clean and fails alone):
build the world, train the ``quick`` ParallelNet branch-parallel (``--nproc``) and the ``quick`` MTP
baseline, evaluate both and the devkit's physics baselines, draw the pictures, tabulate, and write
``report/REPORT.md`` (``launch.experiments.demo_report``). A stage whose output exists is skipped
(``fresh`` redoes everything); each stage's output goes to ``report/logs/<stage>.log``.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.table import Table

from data.atomic import atomic_write_json
from launch import runs
from launch.console import stdout
from launch.experiments.plans import FULL_RASTER

# The demo's training budget and model selection (on top of the `quick` preset): a step cap that fits the
# 30-minute budget on 2 CPU cores, and the best checkpoint chosen on the challenge's held-out train_val
# scenes (600 of its agents), not on the val split the report scores.
DEMO_MAX_STEPS = 550
DEMO_TRAIN_SETTINGS = ("data.val_split=train_val", "data.max_val_samples=600", "train.best_metric=minADE_5")
# a stage that needs another's output is not run when that one failed
DEPENDS_ON = {
    "evaluate ParallelNet": "train ParallelNet",
    "evaluate MTP": "train MTP",
    "pictures: predictions": "evaluate ParallelNet",
    "pictures: MTP predictions": "evaluate MTP",
    "pictures: layers": "train ParallelNet",
    "pictures: curves": "train ParallelNet",
}


@dataclass
class Stage:
    """One step of the demo: a ``parallelnet`` command line and the file whose presence means done."""

    name: str
    argv: list[str]
    done_when: Path | None = None
    seconds: float = 0.0
    status: str = "pending"
    earlier: bool = False  # done by an earlier `parallelnet demo`: ``seconds`` is the time it took then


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
    figs, split, seed = p.report / "figures", p.split, str(p.seed)
    train = ("train", "--config", "quick")
    stages = [
        Stage("world", _cli("world", "--out", str(p.world), "--preset", p.preset, "--seed", seed),
              p.world / "world.json"),
        Stage("train ParallelNet", _cli(*train, "--nproc", str(p.nproc), *common, "--out", str(pn), "--seed",
                                        seed, *p.train_args), runs.checkpoint_file(pn, "best")),
        Stage("train MTP", _cli(*train, *common, "--out", str(mtp), "--seed", seed, "--set", "model.arch=mtp",
                                "--set", f'model.branch_layers=["{FULL_RASTER}"]', *p.mtp_args),
              runs.checkpoint_file(mtp, "best")),
        Stage("evaluate ParallelNet", _cli("evaluate", "--run", str(pn), *common, "--split", split),
              runs.summary_file(pn, split)),
        Stage("evaluate MTP", _cli("evaluate", "--run", str(mtp), *common, "--split", split),
              runs.summary_file(mtp, split)),
    ]
    for name, folder in (("constant velocity", cv), ("physics oracle", po)):
        argv = _cli("evaluate", "--baseline", folder.name, *common, "--split", split, "--out",
                    str(runs.eval_dir(folder, split)))
        stages.append(Stage(f"evaluate {name}", argv, runs.summary_file(folder, split)))
    labels = ("ParallelNet (quick)", "MTP (quick)", "Physics oracle", "Constant velocity")
    stages.append(Stage("compare", _cli(
        "compare", str(pn), str(mtp), str(po), str(cv), "--split", split, "--labels", *labels, "--title",
        f"Demo: quick models on the {p.preset} world", "--name", "demo", "--out", str(p.report / "tables"),
    )))
    pictures = (
        ("pictures: predictions", ("predictions", "--run", str(pn), "--split", split, "--select", "turning"),
         "predictions.png"),
        ("pictures: MTP predictions",
         ("predictions", "--run", str(mtp), "--split", split, "--select", "turning"), "predictions_mtp.png"),
        ("pictures: fusion", ("fusion", "--run", str(pn), "--split", split), "fusion.png"),
        ("pictures: layers", ("layers", "--run", str(pn), "--split", split), "layers.png"),
        ("pictures: curves", ("curves", str(pn), str(mtp)), "curves.png"),
        ("pictures: map", ("map", *common, "--split", split), "map.png"),
    )
    stages += [Stage(name, _cli("visualize", *a, "--out", str(figs / png))) for name, a, png in pictures]
    return stages


def run_stage(stage: Stage, log_dir: Path) -> int:
    """Run one stage as a subprocess; its output streams to the terminal and to ``log_dir/<stage>.log``."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / (stage.name.replace(":", "").replace(" ", "_") + ".log")
    cmd = [sys.executable, "-m", "launch.cli", *stage.argv[1:]]
    stdout.rule(f"[bold]{stage.name}[/]")
    stdout.print(f"[dim]$ {' '.join(shlex.quote(a) for a in stage.argv)}[/]", soft_wrap=True)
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
        color = {"ok": "green", "done earlier": "cyan", "pending": "dim"}.get(s.status, "red")
        table.add_row(s.name, f"[{color}]{s.status}[/]", f"{s.seconds:.0f} s" if s.seconds else "")
    total = sum(s.seconds for s in stages)
    table.add_row("[bold]total[/] (every stage's own time)", "", f"[bold]{total:.0f} s[/]")
    return table


def demo_plan(preset: str, world: Path | None, runs_dir: Path, report: Path, nproc: int, seed: int,
              max_steps: int, epochs: int | None, overrides: list[str]) -> DemoPlan:
    """The plan of ``parallelnet demo`` for a world preset and the training flags both models get."""
    train_args: list[str] = ["--max-steps", str(max_steps)] if max_steps else []
    if preset != "mini":  # the mini world has no train_val scenes of its own to select on
        for o in DEMO_TRAIN_SETTINGS:
            train_args += ["--set", o]
    if epochs is not None:
        train_args += ["--epochs", str(epochs)]
    for o in overrides:
        train_args += ["--set", o]
    return DemoPlan(
        world=world or Path("worlds") / preset,
        version="v1.0-mini" if preset == "mini" else "v1.0-trainval",
        preset=preset,
        runs=runs_dir,
        report=report,
        split="mini_val" if preset == "mini" else "val",
        nproc=nproc,
        train_args=train_args,
        mtp_args=list(train_args),
        seed=seed,
    )


def _blocked(stage: Stage, stages: list[Stage]) -> bool:
    """Whether a stage this one needs failed (or the world did)."""
    dep = DEPENDS_ON.get(stage.name)
    return stages[0].status.startswith("failed") or bool(
        dep and next(s for s in stages if s.name == dep).status.startswith(("failed", "not run"))
    )


def stage_times_file(plan: DemoPlan) -> Path:
    """``REPORT/stages.json``: each finished stage's wall seconds and command, kept across resumed demos."""
    return plan.report / "stages.json"


def _recorded(plan: DemoPlan) -> dict[str, dict]:
    path = stage_times_file(plan)
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def _record(plan: DemoPlan, stage: Stage, times: dict[str, dict]) -> None:
    finished = time.strftime("%Y-%m-%d %H:%M")
    times[stage.name] = {"seconds": stage.seconds, "argv": stage.argv, "finished": finished}
    plan.report.mkdir(parents=True, exist_ok=True)
    atomic_write_json(stage_times_file(plan), times)


def run_stages(plan: DemoPlan, fresh: bool = False) -> tuple[list[Stage], float, str | None]:
    """Every stage not done yet (all with ``fresh``); -> the stages with their status and wall seconds
    (a stage done by an earlier demo keeps the seconds it took then, from ``stages.json``), the wall
    seconds of this invocation, and the first stage that failed (``None``: none did)."""
    stages = build_stages(plan)
    if fresh:
        for path in (plan.runs, plan.report / "figures", plan.report / "tables"):
            shutil.rmtree(path, ignore_errors=True)
        stage_times_file(plan).unlink(missing_ok=True)
        stages[0].argv.append("--force")
    times = _recorded(plan)
    t_start = time.perf_counter()
    failed = None
    for stage in stages:
        if stage.done_when is not None and stage.done_when.exists() and not fresh:
            stage.status, stage.earlier = "done earlier", True
            stage.seconds = float(times.get(stage.name, {}).get("seconds", 0.0))
            stage.argv = list(times.get(stage.name, {}).get("argv", stage.argv))  # the command that made it
            stdout.print(f"[cyan]{stage.name}: done already ({stage.done_when}); skipped[/]")
            continue
        if _blocked(stage, stages):  # a failed training leaves no model to evaluate; others still run
            stage.status = "not run (dependency failed)"
            continue
        rc = run_stage(stage, plan.report / "logs")
        if rc != 0:
            failed = failed or stage.name
            stdout.print(f"[bold red]{stage.name} failed (exit {rc}); log: {plan.report / 'logs'}[/]")
        else:
            _record(plan, stage, times)
    return stages, time.perf_counter() - t_start, failed
