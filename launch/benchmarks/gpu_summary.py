"""The summary of ``launch/gpu_check.sh``: every step's status, the tests' counts and the benchmarks'
figures against the goals, as a table and as ``<out>/summary.json``.

    python -m launch.benchmarks.gpu_summary OUT [STRICT]     # STRICT=1: exit 1 when a goal is missed

Goals (the paper config on one GPU): inference <= ``INFER_GOAL_MS`` ms a scene at batch 100 (ParallelNet,
one process, bf16) and training >= ``TRAIN_GOAL`` samples/s (ParallelNet, one process, bf16).
"""

from __future__ import annotations

import json
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from data.atomic import atomic_write_json

INFER_GOAL_MS = 1.0
TRAIN_GOAL = 1000.0
# what the figures are (launch/gpu_check.sh --dry-run prints the same)
NOTES = [
    "ms / scene and samples/s are compute only: synthetic batches on the GPU, no data loading or "
    "rasterization (bench raster and a training run's data wait measure those)",
    "bf16 rows: autocast bf16, loss in fp32; fp32 rows: matmuls strict fp32, convolutions TF32 "
    "(cudnn.allow_tf32, torch's default; env.json records both flags)",
    "one GPU cannot show NCCL point-to-point between ranks (needs 2 GPUs) nor a multi-GPU speed-up: "
    "the runner's ranks here share one GPU, so their step times are not a scaling figure",
]


def _load(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def test_counts(junit: Path) -> dict[str, int] | None:
    """passed / failed / skipped of a pytest ``--junitxml`` file (``None`` when there is none)."""
    try:
        suite = ET.parse(junit).getroot()
    except (OSError, ET.ParseError):
        return None
    suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
    if suite is None:
        return None
    n = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
    return {"passed": n["tests"] - n["failures"] - n["errors"] - n["skipped"],
            "failed": n["failures"] + n["errors"], "skipped": n["skipped"]}


def infer_rows(tag: str, r: dict[str, Any]) -> tuple[list[tuple[str, ...]], bool | None]:
    """Table rows of one ``infer.json``; whether ParallelNet's single-process row meets the goal."""
    rows, met = [], None
    for row in r["rows"]:
        goal = ""
        if row["model"] == "ParallelNet" and row["layout"] == "single":
            met = row["ms_per_scene"] <= INFER_GOAL_MS
            goal = f"<= {INFER_GOAL_MS:g} ms: " + ("met" if met else "MISSED")
        rows.append((f"{tag}: {row['label']}", f"{row['ms_per_scene']:.3f} ms / scene",
                     f"{row['ms_min']:.3f}..{row['ms_max']:.3f}", goal))
    rows += _executor_rows(tag, r.get("executors"), "ms_per_scene", "ms / scene")
    return rows, met


def train_rows(r: dict[str, Any]) -> tuple[list[tuple[str, ...]], bool | None]:
    """Table rows of ``train.json``; whether ParallelNet's single-process row meets the goal."""
    rows, met = [], None
    for row in r["rows"]:
        goal = ""
        if row["layout"] == "single":
            met = row["samples_per_s"] >= TRAIN_GOAL
            goal = f">= {TRAIN_GOAL:g} samples/s: " + ("met" if met else "MISSED")
        rows.append((f"train: {row['label']}", f"{row['samples_per_s']:.0f} samples/s",
                     f"{row['min']:.0f}..{row['max']:.0f}", goal))
    rows += _executor_rows("train", r.get("executors"), "samples_per_s", "samples/s")
    if r.get("stages"):
        t_b, t_f = 1000 * r["stages"]["T_b"], 1000 * r["stages"]["T_f"]
        rows.append(("train: T_b / T_f", f"{t_b:.1f} / {t_f:.1f} ms", "", ""))
    return rows, met


def _executor_rows(tag: str, ex: dict[str, Any] | None, key: str, unit: str) -> list[tuple[str, ...]]:
    if not ex:
        return []
    rows = []
    for e in ex.get("rows", []):
        if e.get("error"):
            rows.append((f"{tag}: executor {e['executor']}", "not run", "", e["error"][:80]))
            continue
        rows.append((f"{tag}: executor {e['executor']}", f"{e[key]:.3f} {unit}", "",
                     "fastest" if e["executor"] == ex.get("fastest") else ""))
    rows.append((f"{tag}: auto picks", str(ex.get("auto")), "", ""))
    return rows


def summarize(out: Path) -> dict[str, Any]:
    """Everything ``gpu_check.sh`` left under ``out``, as one record (also the table's rows)."""
    steps = [json.loads(x) for x in (out / "steps.jsonl").read_text().splitlines() if x.strip()]
    rows: list[tuple[str, ...]] = [
        (f"step {s['step']}", "passed" if s["rc"] == 0 else f"FAILED (exit {s['rc']})",
         f"{s['seconds']} s of {s['limit']}", "") for s in steps
    ]
    tests = test_counts(out / "tests.xml")
    if tests is not None:
        counts = f"{tests['passed']} passed, {tests['failed']} failed, {tests['skipped']} skipped"
        rows.append(("tests", counts, "", ""))
    goals: dict[str, bool | None] = {"inference": None, "training": None}
    for tag in ("infer_bf16", "infer_fp32"):
        r = _load(out / tag / "infer.json")
        if r is not None:
            more, met = infer_rows(tag, r)
            rows += more
            if tag == "infer_bf16":
                goals["inference"] = met
    r = _load(out / "train_bf16" / "train.json")
    if r is not None:
        more, goals["training"] = train_rows(r)
        rows += more
    plan = _load(out / "plan" / "plan.json")
    for v in (plan or {}).get("validation", []):
        rows.append((f"plan: {v['label']}", f"{v['predicted_samples_per_s']:.0f} predicted",
                     f"{v['measured_samples_per_s']:.0f} measured", f"{100 * v['relative_error']:+.0f}%"))
    return {"env": _load(out / "env.json"), "steps": steps, "tests": tests, "goals": goals,
            "rows": [list(x) for x in rows], "notes": NOTES}


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    out, strict = Path(args[0]), len(args) > 1 and args[1] == "1"
    record = summarize(out)
    atomic_write_json(out / "summary.json", record, indent=2)
    table = Table(title=f"gpu_check summary ({out})")
    for col in ("what", "result", "spread / time", "goal"):
        table.add_column(col)
    for row in record["rows"]:
        table.add_row(*row)
    console = Console(width=150)
    console.print(table)
    env = record["env"] or {}
    console.print(f"machine: {env.get('gpu', '?')} x{env.get('gpus', '?')}, torch {env.get('torch', '?')} "
                  f"(CUDA {env.get('cuda', '?')}), {env.get('date', '?')}")
    for note in NOTES:
        console.print(f"note: {note}")
    missed = [k for k, v in record["goals"].items() if v is False]
    unmeasured = [k for k, v in record["goals"].items() if v is None]
    if missed:
        console.print(f"[yellow]goals missed: {', '.join(missed)}[/]")
    if unmeasured:
        console.print(f"[yellow]not measured: {', '.join(unmeasured)}[/]")
    return 1 if strict and (missed or unmeasured) else 0


if __name__ == "__main__":
    sys.exit(main())
