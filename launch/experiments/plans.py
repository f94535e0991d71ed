"""Plans: a table's rows (a training config, or a physics baseline) with the run folders they live in
and the commands that train and evaluate the missing ones. Built-in plans are the paper's tables
(``launch/plans/paper.toml``): ``baselines`` (ParallelNet, MTP, CoverNet, physics oracle, constant
velocity), ``loss`` (MTP vs angle-scaled loss at 3 and 12 modes) and ``layers`` (branch sets {2,3,4},
{1,2,4}, {1,2,3}, {1,2,3,4} with 1 drivable+lane, 2 lane+agents, 3 drivable, 4 agents); a TOML file with
``[[row]]`` tables (``label``, ``config``, ``set``, or ``baseline``) defines others. ``read_tables`` /
``table_plan`` read the ``[[table]]`` files (the paper's and the study's).
"""

from __future__ import annotations

import shlex
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data.physics_baselines import BASELINES
from launch.console import stdout
from launch.evaluation.tables import Row, TableError, row_from_folder
from launch.runs import checkpoint_file, find_summary, folder_evaluate_command, train_command

FULL_RASTER = "drivable+lane+ped_crossing+walkway+agents"  # the single-image baselines' input
FULL_RASTER_OVERRIDE = f'model.branch_layers=["{FULL_RASTER}"]'


@dataclass
class PlanRow:
    """One row of a plan: a training config (preset or TOML path + ``--set`` overrides) or a physics
    baseline; ``name`` is its run folder under the plan's root. ``readout``: ``evaluate --set`` overrides
    (readout settings, e.g. ``model.fusion_readout=coverage``) that score the trained weights another way
    (``RUN/eval/SPLIT+...``); rows that differ only in them share one training. ``seeds``: the study's
    seeds of this row, when not its table's."""

    label: str
    name: str
    config: str | None = None
    overrides: list[str] = field(default_factory=list)
    baseline: str | None = None
    readout: list[str] = field(default_factory=list)
    seeds: tuple[int, ...] = ()


@dataclass
class Plan:
    """A named table: its title, a caption and rows."""

    name: str
    title: str
    rows: list[PlanRow]
    caption: str = ""


PLANS_DIR = Path(__file__).resolve().parent.parent / "plans"
PAPER_FILE = PLANS_DIR / "paper.toml"  # the paper's tables, as data
TABLE_KEYS = {"name", "title", "caption", "seeds", "plan", "row"}
ROW_KEYS = {"label", "name", "base", "set", "readout", "baseline", "seeds"}


def read_tables(path: Path) -> list[dict[str, Any]]:
    """The ``[[table]]``s of a table file (``launch/plans/paper.toml``, ``study.toml``); ``ValueError``
    naming the file and the bad table or row."""
    with open(path, "rb") as f:
        tables = tomllib.load(f).get("table", [])
    for i, t in enumerate(tables):
        rows = t.get("row", [])
        bad = set(t) - TABLE_KEYS | {f"row {j}: {k}" for j, r in enumerate(rows) for k in set(r) - ROW_KEYS}
        names = [r.get("name") for r in rows]
        if (bad or "name" not in t or ("plan" in t) == bool(rows)
                or not all(r.get("label") and r.get("name") for r in rows) or len(set(names)) < len(names)):
            raise ValueError(f"{path}: table {i} ({t.get('name', '?')}) needs a name and either a built-in "
                             "plan or rows, each with a label and a name of its own (keys "
                             f"{sorted(TABLE_KEYS)}; a row's {sorted(ROW_KEYS)})"
                             + (f"; unknown: {sorted(bad)}" if bad else ""))
    return tables


def _table_row(raw: dict[str, Any], earlier: dict[str, PlanRow], config: str,
               fields: dict[str, str]) -> PlanRow:
    """One ``[[table.row]]`` as a ``PlanRow`` over ``config``, its strings filled from ``fields``;
    ``ValueError`` for a ``base`` that is no earlier row of its table or an unknown ``{field}``."""
    def fill(items: list[str]) -> list[str]:
        try:
            return [s.format_map(fields) for s in items]
        except KeyError as err:
            known = ", ".join("{" + k + "}" for k in fields) or "none"
            raise ValueError(f"plan row {raw['name']!r}: unknown field {{{err.args[0]}}} (known: {known})"
                             ) from None

    if raw.get("baseline"):
        return PlanRow(raw["label"], raw["name"], baseline=raw["baseline"])
    base = raw.get("base")
    if base is not None and base not in earlier:
        raise ValueError(f"plan row {raw['name']!r} has base {base!r}, which is no earlier row of its "
                         f"table ({', '.join(earlier) or 'none'})")
    overrides = [*(earlier[base].overrides if base else []), *fill(raw.get("set", []))]
    label, name = fill([raw["label"], raw["name"]])
    return PlanRow(label, name, config, overrides, readout=fill(raw.get("readout", [])),
                   seeds=tuple(raw.get("seeds", ())))


def table_plan(table: dict[str, Any], config: str, fields: dict[str, str] | None = None) -> Plan:
    """A ``[[table]]`` of ``read_tables`` as a ``Plan`` over ``config`` (``plan = NAME``: that built-in
    plan's rows under the table's name)."""
    if "plan" in table:
        plan = builtin_plan(table["plan"], config)
        plan.name = table["name"]
        return plan
    earlier: dict[str, PlanRow] = {}
    for raw in table["row"]:
        row = _table_row(raw, earlier, config, fields or {})
        earlier[row.name] = row
    return Plan(table["name"], table["title"], list(earlier.values()), table.get("caption", ""))


def builtin_plan(name: str, config: str = "paper") -> Plan:
    """The paper's three tables (``launch/plans/paper.toml``) as plans over ``config`` (a preset name or a
    TOML path): ``baselines``, ``loss``, ``layers``; ``ValueError`` for another name."""
    for table in read_tables(PAPER_FILE):
        if table["name"] == name and "plan" not in table:
            return table_plan(table, config)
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


def row_train_args(pr: PlanRow, extra: list[str] | None) -> list[str]:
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
        ev = folder_evaluate_command(run_dir, split, pr.baseline, dataroot, version)
        cmds = (
            []
            if pr.baseline
            else [
                train_command(
                    run_dir, pr.config, pr.overrides, dataroot, version, row_train_args(pr, extra_train)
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
        if not pr.baseline and not checkpoint_file(run_dir, "best").is_file():
            missing.append(shlex.split(cmds[0]))
        missing.append(shlex.split(ev))
        todo.extend(missing)
        rows.append(
            Row(pr.label, str(run_dir), config, pr.baseline or "?", None, split, cmds, note="not run yet")
        )
    return rows, todo


def run_cli(argv: list[str]) -> int:
    """Run one ``parallelnet ...`` stage in its own process, like a user at a shell (clean state, clean
    failure boundary); -> its exit code."""
    cmd = [sys.executable, "-m", "launch.cli", *argv[1:]] if argv[0] == "parallelnet" else argv
    stdout.print(f"[bold]$[/] {' '.join(shlex.quote(a) for a in argv)}", soft_wrap=True)
    return subprocess.call(cmd)


def plan_table(
    spec: str,
    config: str,
    root: Path,
    split: str,
    dataroot: str | None,
    version: str | None,
    train_args: list[str],
    execute: bool,
) -> tuple[Plan, list[Row]]:
    """A plan's rows; with ``execute``, its missing rows trained and evaluated first (one subprocess a
    stage), else the commands still to run listed.

    :raises TableError: an unknown plan or a bad plan file, baselines to execute without a dataroot and
        version (exit 2), a failed stage (its exit code)."""
    try:
        plan = load_plan(spec, config)
    except ValueError as err:
        raise TableError(str(err)) from None
    rows, todo = plan_rows(plan, root, split, dataroot, version, train_args)
    if todo and execute:
        if any(r.baseline for r in plan.rows) and not (dataroot and version):
            raise TableError("--execute with physics baselines needs --dataroot and --version")
        for argv in todo:
            rc = run_cli(argv)
            if rc != 0:
                raise TableError(f"stage failed (exit {rc}): {' '.join(argv)}", rc)
        rows, todo = plan_rows(plan, root, split, dataroot, version, train_args)
    elif todo:
        stdout.print(f"[yellow]{len(todo)} commands still to run[/] (or pass --execute):")
        for argv in todo:
            stdout.print("  " + " ".join(shlex.quote(a) for a in argv), soft_wrap=True)
    return plan, rows
