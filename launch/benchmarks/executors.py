"""The branch-executor comparison of ``bench train`` and ``bench infer``: ParallelNet in one process with
each executor (sequential / streams / batched, ``parallel_backbones.executors``), same batch and weights."""

from __future__ import annotations

import copy
from typing import Any

from launch.benchmarks.harness import BenchSpec, Layout, device_of, summarize
from launch.benchmarks.rounds import run_layouts

EXECUTOR_CHOICES = ("sequential", "streams", "batched")


def executor_comparison(
    cfg: Any, batch: int, warmup: int, steps: int, repeats: int, train: bool
) -> dict[str, Any]:
    """ParallelNet in this process on ``cfg.train.device`` (1 thread on CPU) with each branch executor
    (``parallel_backbones.executors``), same batch and weights. -> {"device", "auto", "fastest", "rows"}:
    rows of executor, runs_as (``streams`` runs as ``sequential`` off CUDA), samples/s (min..max), step ms,
    ms a scene, or ``error`` (the executor could not run: ``batched`` refuses autocast, a CUDA failure)."""

    from parallel_backbones.executors import resolve_executor

    device = device_of(cfg)
    rows = []
    for name in EXECUTOR_CHOICES:  # one at a time: an executor that fails there loses only its own row
        c = copy.deepcopy(cfg)
        c.gpu.branch_executor = name
        spec = BenchSpec(c, Layout("single", 1, 1), batch, warmup, steps, repeats, train=train)
        row: dict[str, Any] = {"executor": name, "runs_as": resolve_executor(name, device)}
        try:
            (times,) = run_layouts([spec])
        except Exception as err:  # noqa: BLE001 - recorded in the row: the others are still measured
            rows.append({**row, "error": f"{type(err).__name__}: {' '.join(str(err).split())}"})
            continue
        s = summarize(times, batch)
        rows.append({**row, **s, "ms_per_scene": 1000 / s["samples_per_s"]})
    measured = [r for r in rows if "error" not in r]
    fastest = max(measured, key=lambda r: r["samples_per_s"])["executor"] if measured else None
    return {
        "device": str(device),
        "auto": resolve_executor("auto", device),
        "fastest": fastest,
        "train": train,
        "rows": rows,
    }


def print_executor_table(console: Any, comp: dict[str, Any], batch: int) -> None:
    """The ``executor_comparison`` table, with which executor ``auto`` picks and which was fastest."""
    from rich.table import Table

    what = "training" if comp["train"] else "inference"
    table = Table(title=f"branch executors, {what}, one process on {comp['device']} (batch {batch})")
    for col in ("executor", "runs as", "samples/s", "spread", "step ms", "ms / scene"):
        table.add_column(col, justify="left" if col in ("executor", "runs as") else "right")
    for r in comp["rows"]:
        if "error" in r:
            table.add_row(r["executor"], r["runs_as"], "[red]not run[/]", r["error"][:60], "", "")
            continue
        table.add_row(
            r["executor"],
            r["runs_as"],
            f"{r['samples_per_s']:.1f}",
            f"{r['min']:.1f}..{r['max']:.1f}",
            f"{r['step_ms']:.1f}",
            f"{r['ms_per_scene']:.3f}",
        )
    console.print(table)
    if not comp["device"].startswith("cuda"):
        console.print("  (no CUDA here: 'streams' runs as 'sequential', the same code path)")
    note = "" if comp["auto"] == comp["fastest"] else " [yellow](auto is not the fastest measured here)[/]"
    console.print(
        f"  gpu.branch_executor=auto picks '{comp['auto']}' on {comp['device']}; "
        f"fastest measured: '{comp['fastest']}'{note}"
    )

