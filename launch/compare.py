"""Comparison and ablation tables (markdown + JSON) in the paper's layout, from evaluated runs or a plan.

    parallelnet compare runs/parallelnet runs/mtp runs/constant_velocity --split val --out report/tables
    parallelnet compare --plan baselines --root runs/paper --dataroot worlds/small --version v1.0-trainval
    parallelnet compare --plan layers --root runs/paper ... --execute   # train + evaluate missing rows

Columns are the paper's: minADE5, minADE10, MissRateTop5, MissRateTop10, minFDE1, offRoadRate (the
devkit's ``MinADEK_5``, ``MinADEK_10``, ``MissRateTopK_2_5``, ``MissRateTopK_2_10``, ``MinFDEK_1``,
``OffRoadRate`` from ``parallelnet evaluate``). Every row names its run folder, its config and the
commands that reproduce it. Built-in plans are the paper's tables: ``baselines`` (ParallelNet, MTP,
CoverNet, physics oracle, constant velocity), ``loss`` (MTP vs angle-scaled loss at 3 and 12 modes) and
``layers`` (branch sets {2,3,4}, {1,2,4}, {1,2,3}, {1,2,3,4} with 1 drivable+lane, 2 lane+agents,
3 drivable, 4 agents); a TOML file with ``[[row]]`` tables (``label``, ``config``, ``set``, or
``baseline``) defines others.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from data.atomic import atomic_write_json, atomic_write_text
from data.physics_baselines import BASELINES
from launch.evaluate import PAPER_COLUMNS, eval_dir, evaluate_command, scalar_metrics

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors: one unbroken line, on stderr

PAPER_LAYERS = {1: "drivable+lane", 2: "lane+agents", 3: "drivable", 4: "agents"}
FULL_RASTER = "drivable+lane+ped_crossing+walkway+agents"  # the single-image baselines' input
FULL_RASTER_OVERRIDE = f'model.branch_layers=["{FULL_RASTER}"]'


@dataclass
class PlanRow:
    """One row of a plan: a training config (preset or TOML path + ``--set`` overrides) or a physics
    baseline; ``name`` is its run folder under the plan's root. ``readout``: ``evaluate --set`` overrides
    (readout settings, e.g. ``model.fusion_readout=coverage``) that score the trained weights another way
    (``RUN/eval/SPLIT+...``); rows that differ only in them share one training."""

    label: str
    name: str
    config: str | None = None
    overrides: list[str] = field(default_factory=list)
    baseline: str | None = None
    readout: list[str] = field(default_factory=list)


@dataclass
class Plan:
    """A named table: its title, a caption and rows."""

    name: str
    title: str
    rows: list[PlanRow]
    caption: str = ""


def _layers(ids: tuple[int, ...]) -> str:
    names = ",".join(f'"{PAPER_LAYERS[i]}"' for i in ids)
    return f"model.branch_layers=[{names}]"


def builtin_plan(name: str, config: str = "paper") -> Plan:
    """The paper's three tables as plans over ``config`` (``paper`` or ``quick``, or a TOML path).

    Override keys follow ``launch/config.py``: ``model.arch``, ``model.num_modes``,
    ``model.num_branch_modes``, ``model.branch_layers``, ``loss.angle_scaling``. MTP and CoverNet take one
    image, the full raster (:data:`FULL_RASTER`), as the devkit's ``InputRepresentation`` draws it.
    """
    if name == "baselines":
        return Plan(
            "baselines",
            "Comparison with the baselines (paper Table 3 layout)",
            [
                PlanRow("MTP", "mtp", config, ["model.arch=mtp", FULL_RASTER_OVERRIDE]),
                PlanRow("CoverNet", "covernet", config, ["model.arch=covernet", FULL_RASTER_OVERRIDE]),
                PlanRow("Physics oracle", "physics_oracle", baseline="physics_oracle"),
                PlanRow("Constant velocity", "constant_velocity", baseline="constant_velocity"),
                PlanRow("ParallelNet", "parallelnet", config, []),
            ],
        )
    if name == "loss":
        # "K modes" is the whole model's mode count, as in the paper, where every branch is an MTP model
        # of K modes: the branches' hypotheses (K_b) follow K, so the 3-mode rows are sparse models and
        # the 12-mode rows dense ones, not one model read out at two lengths (with the ``select`` fusion,
        # K alone only changes how many of the same hypotheses are returned)
        rows = []
        for modes in (12, 3):
            rows.append(
                PlanRow(
                    f"Angle scaled loss {modes} modes",
                    f"loss-angle-{modes}",
                    config,
                    [f"model.num_modes={modes}", f"model.num_branch_modes={modes}",
                     "loss.angle_scaling=described"],
                )
            )
            rows.append(
                PlanRow(
                    f"MTP loss {modes} modes",
                    f"loss-mtp-{modes}",
                    config,
                    [f"model.num_modes={modes}", f"model.num_branch_modes={modes}",
                     "loss.angle_scaling=none"],
                )
            )
        return Plan("loss", "Loss function ablation (paper Table 1 layout)", rows)
    if name == "layers":
        sets = ((2, 3, 4), (1, 2, 4), (1, 2, 3), (1, 2, 3, 4))
        rows = [
            PlanRow(", ".join(map(str, ids)), "layers-" + "".join(map(str, ids)), config, [_layers(ids)])
            for ids in sets
        ]
        caption = "rasterized layer ablation, " + ", ".join(f"{i}: {n}" for i, n in PAPER_LAYERS.items())
        return Plan("layers", "Rasterized layer ablation (paper Table 2 layout)", rows, caption)
    raise ValueError(f"unknown plan {name!r}; built-in plans are baselines, loss, layers (or a TOML path)")


def load_plan(spec: str, config: str = "paper") -> Plan:
    """A built-in plan name or a TOML file::

    title = "My table"
    [[row]]
    label = "ParallelNet, 6 modes"
    config = "quick"
    set = ["model.num_modes=6"]
    [[row]]
    label = "Constant velocity"
    baseline = "constant_velocity"
    """
    path = Path(spec)
    if not path.suffix == ".toml":
        return builtin_plan(spec, config)
    if not path.is_file():
        raise ValueError(f"plan file {path} does not exist")
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    rows = []
    for i, r in enumerate(doc.get("row", [])):
        unknown = set(r) - {"label", "name", "config", "set", "baseline"}
        if unknown:
            raise ValueError(
                f"{path}: row {i} has unknown keys {sorted(unknown)} "
                "(allowed: label, name, config, set, baseline)"
            )
        if "label" not in r or ("config" not in r and "baseline" not in r):
            raise ValueError(f"{path}: row {i} needs a label and either config or baseline")
        if r.get("baseline") and r["baseline"] not in BASELINES:
            raise ValueError(f"{path}: row {i}: baseline must be one of {', '.join(BASELINES)}")
        name = r.get("name") or "".join(c if c.isalnum() else "-" for c in r["label"].lower()).strip("-")
        rows.append(PlanRow(r["label"], name, r.get("config"), list(r.get("set", [])), r.get("baseline")))
    if not rows:
        raise ValueError(f"{path}: a plan needs at least one [[row]]")
    return Plan(path.stem, doc.get("title", path.stem), rows, doc.get("caption", ""))


# --------------------------------------------------------------------------------------------------
# Rows from evaluated folders
# --------------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One table row: metrics (devkit flattened names) and how to reproduce them."""

    label: str
    run: str
    config: str | None
    arch: str
    metrics: dict[str, float] | None
    split: str | None
    commands: list[str]
    num_predictions: int | None = None
    ms_per_scene: float | None = None
    note: str = ""
    selected_on: str | None = None  # the split that chose the checkpoint (None: the latest weights)


def find_summary(path: Path, split: str | None, readout: list[str] | None = None) -> Path | None:
    """``summary.json`` of an evaluation folder, or of ``RUN/eval/<split>/`` (any split if None and one;
    with ``readout`` overrides, of ``RUN/eval/<split>+...``: ``launch.evaluate.eval_dir``)."""
    path = Path(path)
    if (path / "summary.json").is_file():
        return path / "summary.json"
    if split is not None:
        p = eval_dir(path, split, readout) / "summary.json"
        return p if p.is_file() else None
    found = sorted((path / "eval").glob("*/summary.json"))
    return found[0] if len(found) == 1 else None


def train_command(
    run_dir: Path,
    config: str | None,
    overrides: list[str],
    dataroot: str | None,
    version: str | None,
    extra: list[str] | None = None,
) -> str:
    """The ``parallelnet train`` command line that writes ``run_dir``."""
    parts = ["parallelnet", "train", "--config", config or str(Path(run_dir) / "config.toml")]
    if dataroot:
        parts += ["--dataroot", str(dataroot)]
    if version:
        parts += ["--version", version]
    parts += ["--out", str(run_dir)]
    for o in overrides:
        parts += ["--set", o]
    parts += list(extra or [])
    return " ".join(shlex.quote(p) for p in parts)


def plan_evaluate_command(
    run_dir: Path,
    split: str | None,
    baseline: str | None = None,
    dataroot: str | None = None,
    version: str | None = None,
    readout: list[str] | None = None,
) -> str:
    """The ``parallelnet evaluate`` command line of a plan row (a run folder or a physics baseline)."""
    if baseline:
        return evaluate_command(
            baseline=baseline,
            split=split,
            dataroot=dataroot,
            version=version,
            out=Path(run_dir) / "eval" / str(split),
        )
    return evaluate_command(run=Path(run_dir), split=split, dataroot=dataroot, version=version,
                            overrides=readout)


def row_from_folder(path: Path, split: str | None, label: str | None = None) -> Row:
    """A row from a run (or baseline) folder evaluated by ``parallelnet evaluate``."""
    path = Path(path)
    summary_path = find_summary(path, split)
    if summary_path is None:
        cmd = plan_evaluate_command(path, split)
        return Row(
            label or path.name,
            str(path),
            None,
            "?",
            None,
            split,
            [cmd],
            note=f"not evaluated on {split or 'any split'}: `{cmd}`",
        )
    s = json.loads(summary_path.read_text())
    run_dir = Path(s.get("run") or path)
    commands = []
    if s.get("kind") == "run":
        commands.append(train_command(run_dir, s.get("config"), [], s.get("dataroot"), s.get("version")))
    commands.append(s.get("command") or plan_evaluate_command(run_dir, s.get("split")))
    timing = s.get("timing") or {}
    return Row(
        label or _default_label(s, run_dir),
        str(run_dir),
        s.get("config"),
        s.get("arch", "?"),
        scalar_metrics(s["metrics"]),
        s.get("split"),
        commands,
        s.get("num_predictions"),
        timing.get("ms_per_scene"),
        selected_on=s.get("selected_on"),
    )


def _default_label(summary: dict[str, Any], run_dir: Path) -> str:
    names = {
        "parallelnet": "ParallelNet",
        "mtp": "MTP",
        "covernet": "CoverNet",
        "physics_oracle": "Physics oracle",
        "constant_velocity": "Constant velocity",
    }
    arch = summary.get("arch", "")
    base = names.get(arch, arch or run_dir.name)
    return base if run_dir.name in (arch, base) else f"{base} ({run_dir.name})"


# --------------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------------


def _best(rows: list[Row]) -> dict[str, float]:
    best = {}
    for _, key in PAPER_COLUMNS:
        vals = [
            r.metrics[key] for r in rows if r.metrics and key in r.metrics and math.isfinite(r.metrics[key])
        ]
        if vals:
            best[key] = min(vals)  # every column of the paper's table is lower-is-better
    return best


def to_markdown(title: str, rows: list[Row], caption: str = "", context: str = "") -> str:
    """The paper's table layout in markdown (best value of each column in bold), then provenance."""
    best = _best(rows)
    head = "| Method | " + " | ".join(h for h, _ in PAPER_COLUMNS) + " | run | config |"
    lines = [f"### {title}", ""]
    if context:
        lines += [context, ""]
    lines += [head, "|" + "---|" * (len(PAPER_COLUMNS) + 3)]
    for r in rows:
        cells = []
        for _, key in PAPER_COLUMNS:
            if r.metrics is None or key not in r.metrics:
                cells.append("n/a")
                continue
            v = f"{r.metrics[key]:.3f}"
            cells.append(f"**{v}**" if len(rows) > 1 and r.metrics[key] == best.get(key) else v)
        lines.append(
            f"| {r.label} | "
            + " | ".join(cells)
            + f" | `{r.run}` | "
            + (f"`{r.config}`" if r.config else "devkit physics model")
            + " |"
        )
    if caption:
        lines += ["", f"*{caption}*"]
    lines += ["", "Reproduce:", ""]
    for r in rows:
        lines.append(f"- {r.label}:" + (f" ({r.note})" if r.note else ""))
        lines += [f"  - `{c}`" for c in r.commands]
    return "\n".join(lines) + "\n"


def to_rich(title: str, rows: list[Row]) -> Table:
    """The same table for the terminal."""
    best = _best(rows)
    table = Table(title=title)
    table.add_column("method", no_wrap=True)
    for h, _ in PAPER_COLUMNS:
        table.add_column(h, justify="right", no_wrap=True)
    table.add_column("run", overflow="fold")
    for r in rows:
        cells = []
        for _, key in PAPER_COLUMNS:
            if r.metrics is None or key not in r.metrics:
                cells.append("[dim]n/a[/]")
            else:
                v = f"{r.metrics[key]:.3f}"
                is_best = len(rows) > 1 and r.metrics[key] == best.get(key)
                cells.append(f"[bold green]{v}[/]" if is_best else v)
        table.add_row(r.label, *cells, Path(r.run).name)
    return table


def write_tables(
    out_dir: Path, name: str, title: str, rows: list[Row], caption: str = "", context: str = ""
) -> tuple[Path, Path]:
    """``out_dir/<name>.md`` and ``out_dir/<name>.json`` (atomic writes)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / f"{name}.md"
    js = out_dir / f"{name}.json"
    atomic_write_json(
        js,
        {
            "title": title,
            "caption": caption,
            "context": context,
            "columns": [{"header": h, "devkit_name": k} for h, k in PAPER_COLUMNS],
            "rows": [asdict(r) for r in rows],
        },
        indent=2,
    )
    atomic_write_text(md, to_markdown(title, rows, caption, context))
    return md, js


# --------------------------------------------------------------------------------------------------
# Plans: rows, and training + evaluating what is missing
# --------------------------------------------------------------------------------------------------


def _row_train_args(pr: PlanRow, extra: list[str] | None) -> list[str]:
    """The plan's extra training arguments for one row: a row that trains a single-image baseline
    (``model.arch=mtp`` / ``covernet``, which train in one process) drops ``--nproc`` (the branch-parallel
    runner's option), so ``--train-arg=--nproc=2`` can serve a whole table."""
    extra = list(extra or [])
    arch = next(
        (
            o.split("=", 1)[1].strip().strip("\"'")
            for o in pr.overrides
            if o.split("=", 1)[0].strip() == "model.arch"
        ),
        "parallelnet",
    )
    if arch == "parallelnet":
        return extra
    out, skip = [], False
    for a in extra:
        if skip:
            skip = False
        elif a == "--nproc":
            skip = True
        elif not a.startswith("--nproc="):
            out.append(a)
    return out


def plan_rows(
    plan: Plan,
    root: Path,
    split: str,
    dataroot: str | None,
    version: str | None,
    extra_train: list[str] | None = None,
) -> tuple[list[Row], list[list[str]]]:
    """Rows of a plan (evaluated folders under ``root``) and the commands still to run, as argv lists."""
    rows, todo = [], []
    for pr in plan.rows:
        run_dir = Path(root) / pr.name
        ev = plan_evaluate_command(run_dir, split, pr.baseline, dataroot, version)
        cmds = (
            []
            if pr.baseline
            else [
                train_command(
                    run_dir, pr.config, pr.overrides, dataroot, version, _row_train_args(pr, extra_train)
                )
            ]
        )
        cmds.append(ev)
        config = None if pr.baseline else " ".join([str(pr.config), *(f"--set {o}" for o in pr.overrides)])
        if find_summary(run_dir, split) is not None:
            row = row_from_folder(run_dir, split, pr.label)
            row.commands, row.config = cmds, config
            rows.append(row)
            continue
        missing = []
        if not pr.baseline and not (run_dir / "best.pt").is_file():
            missing.append(shlex.split(cmds[0]))
        missing.append(shlex.split(ev))
        todo.extend(missing)
        rows.append(
            Row(pr.label, str(run_dir), config, pr.baseline or "?", None, split, cmds, note="not run yet")
        )
    return rows, todo


def _run_cli(argv: list[str]) -> int:
    # Each stage in its own process, like a user at a shell: clean state, clean failure boundary.
    cmd = [sys.executable, "-m", "launch.cli", *argv[1:]] if argv[0] == "parallelnet" else argv
    console.print(f"[bold]$[/] {' '.join(shlex.quote(a) for a in argv)}", soft_wrap=True)
    return subprocess.call(cmd)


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
        help="baselines | loss | layers (the paper's tables), study (all three, seeded; launch/study.py) "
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


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet compare``."""
    if not args.runs and not args.plan:
        err_console.print(
            "[bold red]compare:[/] give evaluated run folders or --plan baselines|loss|layers|FILE.toml"
        )
        return 2
    caption, context = "", ""
    if args.plan == "study":
        from launch.study import run_study

        return run_study(args, console, err_console, _run_cli)
    if args.plan:
        try:
            plan = load_plan(args.plan, args.config or "paper")
        except ValueError as err:
            err_console.print(f"[bold red]compare:[/] {err}")
            return 2
        split = args.split or "val"
        rows, todo = plan_rows(plan, args.root, split, args.dataroot, args.version, args.train_arg)
        if todo and args.execute:
            if any(r.baseline for r in plan.rows) and not (args.dataroot and args.version):
                err_console.print(
                    "[bold red]compare:[/] --execute with physics baselines needs --dataroot and --version"
                )
                return 2
            for argv in todo:
                rc = _run_cli(argv)
                if rc != 0:
                    err_console.print(f"[bold red]compare:[/] stage failed (exit {rc}): {' '.join(argv)}")
                    return rc
            rows, todo = plan_rows(plan, args.root, split, args.dataroot, args.version, args.train_arg)
        elif todo:
            console.print(f"[yellow]{len(todo)} commands still to run[/] (or pass --execute):")
            for argv in todo:
                console.print("  " + " ".join(shlex.quote(a) for a in argv), soft_wrap=True)
        title, name, caption = args.title or plan.title, args.name or plan.name, plan.caption
    else:
        labels = args.labels or []
        if labels and len(labels) != len(args.runs):
            err_console.print(f"[bold red]compare:[/] {len(labels)} labels for {len(args.runs)} runs")
            return 2
        rows = [
            row_from_folder(p, args.split, labels[i] if labels else None) for i, p in enumerate(args.runs)
        ]
        title, name = args.title or "Comparison", args.name or "compare"
    splits = sorted({r.split for r in rows if r.metrics is not None and r.split})
    if len(splits) > 1:
        err_console.print(f"[bold red]compare:[/] rows come from different splits {splits}; pass --split")
        return 2
    leaks = [r.label for r in rows if r.metrics is not None and r.selected_on and r.selected_on == r.split]
    if leaks and not args.allow_selection_on_reported_split:
        err_console.print(
            f"[bold red]compare:[/] {', '.join(leaks)}: checkpoint chosen on {splits[0]!r}, the split the "
            "table reports; retrain selecting on train_val (data.val_split=train_val) or pass "
            "--allow-selection-on-reported-split"
        )
        return 2
    context = f"Split `{splits[0]}`." if splits else ""
    console.print(to_rich(title, rows))
    md, js = write_tables(args.out, name, title, rows, caption, context)
    console.print(f"wrote {md} and {js}")
    return 0
