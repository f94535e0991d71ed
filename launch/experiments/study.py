"""The seeded study (``parallelnet compare --plan study``): the tables of ``launch/plans/study.toml`` (the
paper's three and the branch side), each row trained with several seeds, resumable anywhere
(docs/evaluation.md, "The seeded study").

    code = run_study(StudyOptions(config="study", root=Path("runs/study"), dataroot="worlds/small",
                                  version="v1.0-trainval", execute=True))

Jobs (``study_jobs``: a table, row and seed, seed-major) train (or resume) then evaluate; each finished job's
evaluation summary is recorded in ``<results>/<table>/<row>-s<seed>.json`` and a job whose file exists is
done. ``<results>/<table>.md`` / ``.json`` give per column the mean over the seeds and its range.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shlex
import statistics
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.table import Table

from data.atomic import atomic_write_json, atomic_write_text
from launch.config import ConfigError, load_config
from launch.console import fail, stdout
from launch.evaluation.tables import PAPER_COLUMNS, scalar_metrics
from launch.experiments.plans import (
    PLANS_DIR,
    Plan,
    PlanRow,
    read_tables,
    row_train_args,
    run_cli,
    table_plan,
)
from launch.runs import (
    checkpoint_file,
    config_file,
    find_summary,
    folder_evaluate_command,
    metrics_file,
    train_command,
    training_finished,
)


@dataclass
class Job:
    """One (table, row, seed): its run folder and where its result file goes."""

    table: str
    row: PlanRow
    seed: int | None  # None: a physics baseline (deterministic, evaluated once)
    run_dir: Path
    result: Path


STUDY_FILE = PLANS_DIR / "study.toml"  # the study's tables, as data


def study_fields(config: str) -> dict[str, str]:
    """What the study file's strings may name (``{decoder}``, ``{union}``, ``{layers}``), from ``config``."""
    m = load_config(config).model
    return {"decoder": m.fusion_decoder, "union": str(len(m.branch_layers) * m.num_branch_modes),
            "layers": ",".join(json.dumps(name) for name in m.branch_layers)}


def study_table_names(path: Path = STUDY_FILE) -> list[str]:
    return [t["name"] for t in read_tables(path)]


def study_plans(config: str, path: Path = STUDY_FILE) -> list[tuple[Plan, tuple[int, ...]]]:
    """The study's tables (``launch/plans/study.toml``) as (``Plan``, seeds) over ``config``; ``ValueError``
    for a table without seeds (and as ``table_plan``)."""
    fields = study_fields(config)
    out = []
    for t in read_tables(path):
        if not t.get("seeds"):
            raise ValueError(f"{path}: study table {t['name']!r} needs its seeds (seeds = [0, 1])")
        out.append((table_plan(t, config, fields), tuple(t["seeds"])))
    return out


def row_cache(row: PlanRow, train_args: list[str]) -> tuple[list[str], str | None]:
    """A row that changes raster settings reads its own raster cache: ``train_args`` with ``data.cache=ROOT``
    turned into ``ROOT+<the row's raster settings>``, and that cache's root (``None`` for the others)."""
    raster = [o.strip() for o in row.overrides if o.strip().startswith("raster.")]
    if not raster:
        return train_args, None
    out, root = [], None
    for a in train_args:
        flag, _, kv = a.partition("=") if a.startswith("--set=") else ("", "", a)
        if kv.startswith("data.cache="):
            root = kv.split("=", 1)[1].strip().strip("\"'") + "+" + "+".join(raster)
            kv = f"data.cache={root}"
            a = f"{flag}={kv}" if flag else kv
        out.append(a)
    return out, root


def rasterize_command(row: PlanRow, cache: str, dataroot: str | None, version: str | None) -> list[str]:
    """The ``parallelnet rasterize`` command that writes a row's own cache (train, train_val, val)."""
    argv = ["parallelnet", "rasterize", "--config", str(row.config), "--cache", cache, "--quiet"]
    argv += [x for o in row.overrides if o.startswith("raster.") for x in ("--set", o)]
    argv += ["--dataroot", dataroot] if dataroot else []
    argv += ["--version", version] if version else []
    return [*argv, *(x for split in ("train", "train_val", "val") for x in ("--split", split))]


def _run_key(row: PlanRow) -> str:
    """Rows that train the same thing share a run: the resolved config of the row (seed and readout
    aside). A row whose settings this code does not know yet trains its own run (listing it works; its
    training stops on the config's own error)."""
    try:
        return json.dumps(load_config(str(row.config), row.overrides).to_dict(), sort_keys=True)
    except ConfigError:
        return f"row {row.name}"


def study_jobs(config: str, root: Path, results: Path) -> list[Job]:
    """Every job of the study, seed-major (all rows' seed 0, then seed 1, ...)."""
    names: dict[str, str] = {}
    jobs: list[tuple[int, int, Job]] = []
    for t, (plan, seeds) in enumerate(study_plans(config)):
        for pr in plan.rows:
            if pr.baseline:
                result = results / plan.name / f"{pr.name}.json"
                jobs.append((-1, t, Job(plan.name, pr, None, root / pr.name, result)))
                continue
            base = names.setdefault(_run_key(pr), pr.name)
            for s in pr.seeds or seeds:
                run = root / f"{base}-s{s}"
                jobs.append((s, t, Job(plan.name, pr, s, run, results / plan.name / f"{pr.name}-s{s}.json")))
    jobs.sort(key=lambda j: (j[0], j[1]))
    return [j for _, _, j in jobs]


def job_commands(job: Job, split: str, dataroot: str | None, version: str | None,
                 train_args: list[str]) -> list[list[str]]:
    """The commands still needed for ``job`` (argv lists): train (or resume), then evaluate."""
    ev = shlex.split(folder_evaluate_command(job.run_dir, split, job.row.baseline, dataroot, version,
                                             job.row.readout))
    if job.row.baseline:
        return [] if find_summary(job.run_dir, split) else [ev]
    cmds = []
    last = checkpoint_file(job.run_dir, "last")
    finished = checkpoint_file(job.run_dir, "best").is_file() and _finished(job.run_dir)
    if not finished:
        argv = shlex.split(train_command(job.run_dir, job.row.config, job.row.overrides, dataroot, version,
                                         [*train_args, "--seed", str(job.seed)]))
        cmds.append([*argv, "--resume"] if last.is_file() else argv)
    if not finished or find_summary(job.run_dir, split, job.row.readout) is None:
        cmds.append(ev)
    return cmds


def _finished(run_dir: Path) -> bool:
    """A run whose training loop ended (``launch.runs.training_finished`` with its own ``train.epochs``)."""
    if not metrics_file(run_dir).is_file() or not config_file(run_dir).is_file():
        return False
    return training_finished(run_dir, load_config(str(config_file(run_dir))).train.epochs)


def _setting(cfg: Any, key: str) -> Any:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def stale_reason(job: Job) -> str | None:
    """Why what exists for ``job`` no longer matches its row (a row's definition changed after the job
    was recorded or trained), or None. A result file must carry the row's overrides and readout; a run
    folder's ``config.toml`` must hold the row's value for every key the row overrides (other keys, such
    as the dataroot, the cache or the seed, come from the command line and may differ)."""
    if job.result.is_file():
        try:
            record = json.loads(job.result.read_text())
        except (OSError, ValueError):
            return f"{job.result} is not a readable result file; delete it and the job runs again"
        # files recorded before the row's definition was stored in them (no "row_overrides") are taken
        # as they are: their "overrides" may be the evaluation's
        for key, now in (("row_overrides", job.row.overrides), ("row_readout", job.row.readout)):
            if key in record and list(record[key] or []) != list(now or []):
                return (f"{job.result} was recorded with {key} {record[key]}, but row {job.row.name!r} now "
                        f"has {now}; move the file (and the run folder {job.run_dir}, if any) aside to run "
                        "the row as it is defined now")
        return None
    folder_config = config_file(job.run_dir)
    if job.row.baseline or not folder_config.is_file():
        return None
    have, want = load_config(str(folder_config)), load_config(str(job.row.config), job.row.overrides)
    keys = [o.split("=", 1)[0].strip() for o in job.row.overrides]
    changed = [f"{k} {_setting(have, k)!r} -> {_setting(want, k)!r}" for k in keys
               if _setting(have, k) != _setting(want, k)]
    if changed:
        return (f"{job.run_dir} was trained with other settings than row {job.row.name!r} asks for "
                f"({'; '.join(changed)}); move the folder aside to train the row as it is defined now")
    return None


def shared_result(job: Job, jobs: list[Job], split: str) -> Path | None:
    """The result file of another job that trained the same run and scored it the same way (same readout,
    on ``split``), if one is recorded: ``layers-1234-sS`` is ``parallelnet-sS``'s run, so on a machine
    without the run folder its result is copied, not trained again."""
    for other in jobs:
        if (other is not job and other.run_dir == job.run_dir and other.row.readout == job.row.readout
                and other.result.is_file()):
            try:
                if json.loads(other.result.read_text()).get("split") == split and stale_reason(other) is None:
                    return other.result
            except (OSError, ValueError):
                continue  # a damaged result file is no source; the job runs instead
    return None


def job_record(job: Job, split: str, source: Path | None = None) -> dict[str, Any]:
    """The job's result record: its run's evaluation summary on ``split`` or, with ``source``, another
    job's result file of the same run and evaluation (``copied_from``), under this job's table, row and
    seed. Nothing is written: :func:`run_study` checks the record first."""
    if source is None:
        path = find_summary(job.run_dir, split, job.row.readout)
        if path is None:
            raise FileNotFoundError(f"{job.run_dir} has no evaluation on {split}")
        summary = json.loads(path.read_text())
    else:
        summary = {**json.loads(source.read_text()), "copied_from": source.name}
    fields = {"table": job.table, "label": job.row.label, "row": job.row.name, "seed": job.seed,
              "config": job.row.config, "overrides": job.row.overrides,
              "row_overrides": job.row.overrides, "row_readout": job.row.readout}
    record = {**fields, **{k: v for k, v in summary.items() if k not in fields}}
    record.pop("timing_branch_parallel", None)
    return record


# ------------------------------------------------------------------------------------------------ tables
def aggregate(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean, min, max and std of every paper column over a row's seeds, and its mean training time."""
    out: dict[str, Any] = {"n": len(records), "seeds": [r.get("seed") for r in records]}
    for _, key in PAPER_COLUMNS:
        vals = [scalar_metrics(r["metrics"]).get(key) for r in records]
        vals = [v for v in vals if v is not None and math.isfinite(v)]
        if vals:
            out[key] = {"mean": statistics.fmean(vals), "min": min(vals), "max": max(vals),
                        "std": statistics.pstdev(vals) if len(vals) > 1 else 0.0}
    walls = [r["train_wall_s"] for r in records if r.get("train_wall_s")]
    out["train_min"] = statistics.fmean(walls) / 60 if walls else None
    out["selected_on"] = sorted({str(r.get("selected_on")) for r in records})
    return out


COSTS_FILE = "costs.json"  # <results>/costs.json: the counted costs of rows, so tables are quick to rewrite


def _config_cost(results: Path, config: str, overrides: tuple[str, ...],
                 lattice_size: int | None) -> dict[str, Any] | None:
    """``parallel_backbones.cost.config_cost`` of a row's config, kept in ``<results>/costs.json``."""
    from parallel_backbones.cost import config_cost

    model = load_config(config, list(overrides)).model
    if model.arch == "covernet" and not lattice_size:
        return None
    key = json.dumps([dataclasses.asdict(model), lattice_size], sort_keys=True)
    path = results / COSTS_FILE
    known = json.loads(path.read_text()) if path.is_file() else {}
    if key not in known:
        known[key] = config_cost(model, lattice_size).to_dict()
        atomic_write_json(path, known, indent=1)
    return known[key]


def row_cost(row: PlanRow, records: list[dict[str, Any]], results: Path) -> dict[str, Any] | None:
    """Candidates, parameters and training FLOPs a sample of a row, each a ``[min, max]`` over its seeds
    (CoverNet's lattice, and so its size, differs by seed): as the evaluations recorded them, or counted
    from the row's config with the lattice size another CoverNet result recorded for the same seed."""
    costs = [r["cost"] for r in records if r.get("cost")]
    if not costs and not row.baseline:
        sizes: dict[Any, int] = {}
        for f in sorted(results.glob("*/covernet*-s*.json")):
            rec = json.loads(f.read_text())
            sizes.setdefault(rec.get("seed"), (rec.get("cost") or {}).get("lattice_size"))
        costs = [c for r in records if (c := _config_cost(results, str(row.config),
                 (*row.overrides, *row.readout), sizes.get(r.get("seed"))))]
    keys = ("candidates", "parameters", "train_flops_per_sample")
    return {k: [min(c[k] for c in costs), max(c[k] for c in costs)] for k in keys} if costs else None


def _cost_cells(cost: dict[str, Any] | None) -> list[str]:
    if not cost:
        return ["-", "-", "-"]
    spans = [(cost["candidates"], "{:d}"), ([v / 1e6 for v in cost["parameters"]], "{:.2f}"),
             ([v / 1e9 for v in cost["train_flops_per_sample"]], "{:.3f}")]
    return ["-".join(dict.fromkeys(f.format(v) for v in span)) for span, f in spans]


def _cell(stat: dict[str, float] | None, n: int) -> str:
    if stat is None:
        return "n/a"
    return f"{stat['mean']:.3f}" + (f" ({stat['min']:.3f}-{stat['max']:.3f})" if n > 1 else "")


def study_table(plan: Plan, results: Path) -> tuple[list[dict[str, Any]], str]:
    """A table's rows (aggregated over the result files present) and its markdown."""
    rows = []
    for pr in plan.rows:
        # exactly <row>-s<seed>.json: a glob <row>-s*.json would also take another row's files
        # (parallelnet-s* matches parallelnet-soft-s0.json)
        pattern = re.compile(re.escape(pr.name) + (r"\.json" if pr.baseline else r"-s\d+\.json"))
        files = sorted(f for f in (results / plan.name).glob(f"{pr.name}*.json") if pattern.fullmatch(f.name))
        recs = [json.loads(f.read_text()) for f in files]
        cost = row_cost(pr, recs, results) if recs else None
        rows.append({"label": pr.label, "row": pr.name, "overrides": pr.overrides, **aggregate(recs),
                     "cost": cost})
    head = ("| Method | seeds | " + " | ".join(h for h, _ in PAPER_COLUMNS)
            + " | candidates | params (M) | train GFLOP a sample | train min |")
    lines = [f"### {plan.title}", "", "Mean over seeds (min-max); selected on `train_val`, scored on `val`. "
             "Candidates: the modes the readout chooses the K from; GFLOP: one training sample's forward and "
             "backward, counted (`parallel_backbones.cost`).",
             "", head, "|" + "---|" * (len(PAPER_COLUMNS) + 6)]
    for r in rows:
        if not r["n"]:  # no result file yet
            lines.append(f"| {r['label']} | not run | " + " | ".join(["-"] * (len(PAPER_COLUMNS) + 4)) + " |")
            continue
        cells = [_cell(r.get(key), r["n"]) for _, key in PAPER_COLUMNS] + _cost_cells(r["cost"])
        wall = f"{r['train_min']:.1f}" if r["train_min"] else "-"
        lines.append(f"| {r['label']} | {r['n']} | " + " | ".join(cells) + f" | {wall} |")
    if plan.caption:
        lines += ["", f"*{plan.caption}*"]
    return rows, "\n".join(lines) + "\n"


def write_study_tables(config: str, results: Path) -> list[tuple[str, Table]]:
    """``<results>/<table>.md`` and ``.json`` for every table; returns rich tables to print."""
    shown = []
    for plan, _ in study_plans(config):
        rows, md = study_table(plan, results)
        atomic_write_text(results / f"{plan.name}.md", md)
        atomic_write_json(results / f"{plan.name}.json", {"title": plan.title, "rows": rows}, indent=2)
        t = Table(title=plan.title)
        t.add_column("method", no_wrap=True)
        t.add_column("n", justify="right")
        for h, _ in PAPER_COLUMNS:
            t.add_column(h, justify="right")
        for r in rows:
            t.add_row(r["label"], str(r["n"]) if r["n"] else "not run",
                      *(_cell(r.get(k), r["n"]) if r["n"] else "-" for _, k in PAPER_COLUMNS))
        shown.append((plan.name, t))
    return shown


# ------------------------------------------------------------------------------------------------ command
@dataclass
class StudyOptions:
    """What ``run_study`` lists or runs (the ``compare --plan study`` flags)."""

    config: str = "study"
    root: Path = Path("runs")
    results: Path = Path("docs") / "results" / "study"
    split: str = "val"
    dataroot: str | None = None
    version: str | None = None
    train_args: list[str] = field(default_factory=list)
    tables: str | None = None  # comma-separated table names; None: all
    rows: str | None = None  # comma-separated row names; None: all
    execute: bool = False
    allow_selection_on_reported_split: bool = False


def _wanted(spec: str, known: list[str], flag: str, what: str) -> list[str]:
    """The comma-separated names of ``spec``; ``ValueError`` naming the unknown ones."""
    wanted = [t.strip() for t in spec.split(",") if t.strip()]
    unknown = [t for t in wanted if t not in known]
    if unknown or not wanted:
        raise ValueError(f"{flag} {spec!r}: unknown {what}(s) {', '.join(unknown) or '(none given)'}; "
                         f"choose from {', '.join(known)}")
    return wanted


def selected_jobs(jobs: list[Job], options: StudyOptions) -> list[Job]:
    """The jobs of ``--tables`` and ``--rows`` (all when not given); ``ValueError`` for unknown names."""
    if options.tables:
        tables = _wanted(str(options.tables), study_table_names(), "--tables", "table")
        jobs = [j for j in jobs if j.table in tables]
    if options.rows:
        rows = _wanted(str(options.rows), sorted({j.row.name for j in jobs}), "--rows", "row")
        jobs = [j for j in jobs if j.row.name in rows]
    return jobs


def _run_job(job: Job, every_job: list[Job], options: StudyOptions,
             run: Callable[[list[str]], int]) -> tuple[int, bool]:
    """List (or, with ``execute``, run and record) one pending job; -> (exit code, copied)."""
    split = options.split
    source = shared_result(job, every_job, split)
    if source is not None:  # the same run, scored the same way, is recorded under another row
        copied = " (copied)" if options.execute else " (will be copied)"
        stdout.print(f"  {job.result.name}: the same run and evaluation as {source.parent.name}/"
                     f"{source.name}{copied}", soft_wrap=True)
    else:
        train_args, cache = row_cache(job.row, row_train_args(job.row, options.train_args))
        cmds = job_commands(job, split, options.dataroot, options.version, train_args)
        if cache is not None and any(c[1] == "train" for c in cmds):  # the row's cache first (it resumes)
            cmds.insert(0, rasterize_command(job.row, cache, options.dataroot, options.version))
        for argv in cmds:
            if not options.execute:
                stdout.print("  " + " ".join(shlex.quote(a) for a in argv), soft_wrap=True)
            elif (rc := run(argv)) != 0:
                return fail("compare", f"stage failed (exit {rc}): {' '.join(argv)}", rc), False
    if not options.execute:
        return 0, source is not None
    record = job_record(job, split, source)
    if record.get("selected_on") == split and not options.allow_selection_on_reported_split:
        return fail("compare", f"{job.run_dir} was selected on {split!r}, the split it is scored on; "
                    "set data.val_split=train_val (the study preset does) or pass "
                    "--allow-selection-on-reported-split"), False  # nothing recorded: the job stays pending
    atomic_write_json(job.result, record, indent=2)
    write_study_tables(options.config, options.results)
    return 0, source is not None


def run_study(options: StudyOptions, run: Callable[[list[str]], int] = run_cli) -> int:
    """List (or, with ``execute``, run with ``run``) the jobs without a result file, record each as it
    finishes, and write the tables; -> the exit code: 2 for unknown ``tables``/``rows``, a stale record or
    a result chosen on the reported split (unless allowed), a failed stage's own code."""
    results = Path(options.results)
    options.results = results
    every_job = study_jobs(options.config, Path(options.root), results)
    try:
        jobs = selected_jobs(every_job, options)
    except ValueError as err:
        return fail("compare", err)
    stale = [reason for j in jobs if (reason := stale_reason(j)) is not None]
    for reason in stale:
        fail("compare", reason)
    if stale:
        return 2  # nothing run, nothing written: the record and the plan disagree
    pending = [j for j in jobs if not j.result.is_file()]
    stdout.print(f"study: {len(jobs) - len(pending)} of {len(jobs)} jobs recorded in {results}")
    copies = 0
    for job in pending:
        code, copied = _run_job(job, every_job, options, run)
        if code != 0:
            return code
        copies += copied
    if any(j.result.is_file() for j in jobs):  # a listing of a study not begun writes nothing
        for _, table in write_study_tables(options.config, results):
            stdout.print(table)
    if pending and not options.execute:
        stdout.print(f"[yellow]{len(pending) - copies} jobs still to run[/]"
                     + (f", {copies} to copy" if copies else "") + " (pass --execute)")
    return 0
