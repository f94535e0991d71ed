"""Per-scene inference latency at batch 100 (the paper: 5.4 ms a scene on a V100).

    python launch/bench.py infer               # quick preset model, batch 100
    python launch/bench.py infer --quick       # a step of each (for tests)

Layouts: ParallelNet in one process (1 thread and all cores, or the GPU), branch-parallel over ``W``
processes (1 thread a rank), and the devkit's MTP (``nuscenes.prediction.models.mtp.MTP`` with the
same MobileNetV2 width, through ``parallel_backbones.baselines.MTPAdapter``) on one stacked image.
Latency a scene = median batch time / batch, after warm-up; median over rounds (every layout in turn,
``launch.benchmarks.rounds``) with the spread.
Same synthetic batch for all, so rasterization is excluded.
Then ParallelNet in one process with each branch executor (sequential / streams / batched, docs/gpu.md)
on ``--device`` (cpu | cuda); the ``[gpu]`` settings (bf16 autocast, channels_last, compile) apply.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch

from data.atomic import atomic_path
from launch.benchmarks.executors import executor_comparison, print_executor_table
from launch.benchmarks.harness import (
    BenchSpec,
    Layout,
    add_device_arguments,
    machine,
    make_config,
    summarize,
    write_json,
)
from launch.benchmarks.rounds import run_layouts
from parallel_backbones.distributed import available_cores


def _mtp_config(cfg: Any) -> Any:
    c = dataclasses.replace(
        cfg,
        model=dataclasses.replace(
            cfg.model, arch="mtp", branch_layers=["drivable+lane+ped_crossing+walkway+agents"]
        ),
    )
    return c.validate()


def _plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 0.5 * len(rows) + 1.5))
    labels = [r["label"] for r in rows]
    vals = [r["ms_per_scene"] for r in rows]
    err = [[r["ms_per_scene"] - r["ms_min"] for r in rows], [r["ms_max"] - r["ms_per_scene"] for r in rows]]
    ax.barh(labels, vals, xerr=err, capsize=3, color="tab:blue")
    ax.invert_yaxis()
    ax.set_xlabel("ms per scene")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _layouts(cfg: Any, cores: int, gpu: bool, max_world: int, quick: bool) -> list[tuple[str, Any, Layout]]:
    """(model name, config, layout) of every timed row: ParallelNet in one process and branch-parallel
    over every world size that places its branches, then the devkit's MTP in one process."""
    from parallel_backbones.placement import Placement, PlacementError

    todo: list[tuple[str, Any, Layout]] = [("ParallelNet", cfg, Layout("single", 1, 1))]
    if cores > 1 and not gpu and not quick:  # quick: the same code path as 1 thread
        todo.append(("ParallelNet", cfg, Layout("single", 1, cores)))
    for w in range(2, max_world + 1):
        try:
            Placement.from_world(len(cfg.model.branch_layers), w)
        except PlacementError:
            continue
        todo.append(("ParallelNet", cfg, Layout("branch", w, 1)))
    mtp = _mtp_config(cfg)
    todo.append(("devkit MTP", mtp, Layout("single", 1, 1)))
    if cores > 1 and not gpu and not quick:  # quick: the same code path as 1 thread
        todo.append(("devkit MTP", mtp, Layout("single", 1, cores)))
    return todo


def _latency_rows(todo: list[tuple[str, Any, Layout]], all_times: list[list[list[float]]],
                  batch: int) -> list[dict[str, Any]]:
    rows = []
    for (model_name, _, lay), times in zip(todo, all_times, strict=True):
        s = summarize(times, batch)
        per = [1000 * b / batch for b in (batch / s["max"], batch / s["min"])]
        rows.append({
            "model": model_name,
            "label": f"{model_name}: {lay.label.replace(', m=1', '')}",
            "layout": lay.name,
            "world": lay.world,
            "threads": lay.threads,
            "ms_per_scene": 1000 / s["samples_per_s"],
            "ms_min": per[0],
            "ms_max": per[1],
            "scenes_per_s": s["samples_per_s"],
            "batch_ms": s["step_ms"],
        })
    return rows


def _latency_table(rows: list[dict[str, Any]], batch: int) -> Any:
    from rich.table import Table

    table = Table(title=f"inference latency (batch {batch})")
    for col in ("model / layout", "cores", "ms / scene", "spread", "scenes/s", "batch ms"):
        table.add_column(col, justify="left" if col == "model / layout" else "right")
    for r in rows:
        table.add_row(r["label"], str(r["world"] * r["threads"]), f"{r['ms_per_scene']:.2f}",
                      f"{r['ms_min']:.2f}..{r['ms_max']:.2f}", f"{r['scenes_per_s']:.1f}",
                      f"{r['batch_ms']:.0f}")
    return table


def run_infer_benchmark(args: Any) -> dict[str, Any]:
    """The ``bench infer`` subcommand: table, ``infer.json`` and ``infer.png`` in ``args.out``."""
    from rich.console import Console

    console = Console(width=max(120, Console().width))
    quick = bool(args.quick)
    cfg = make_config(args.preset, list(args.set or []), quick, args.device)
    batch = args.batch or (4 if quick else 100)
    warmup, steps, repeats = (1, 1, 1) if quick else (args.warmup, args.steps, args.repeats)
    cores = available_cores()
    gpu = cfg.train.device != "cpu" and torch.cuda.is_available()
    max_world = args.max_world or (torch.cuda.device_count() if gpu else cores)
    if quick:
        max_world = min(max_world, 2)
    todo = _layouts(cfg, cores, gpu, max_world, quick)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    console.print(
        f"[bold]inference benchmark[/]: batch {batch}, {cfg.raster.image_size} px, "
        f"{len(cfg.model.branch_layers)} branches; {warmup} warm-up + {repeats} x {steps} timed batches"
    )
    all_times = run_layouts(
        [BenchSpec(c, lay, batch, warmup, steps, repeats, train=False) for _, c, lay in todo]
    )
    rows = _latency_rows(todo, all_times, batch)
    console.print(_latency_table(rows, batch))
    result = {
        "benchmark": "infer", "machine": machine(), "config": cfg.to_dict(), "batch": batch,
        "warmup": warmup, "steps": steps, "repeats": repeats, "rows": rows, "executors": None,
        "gpu_settings": dataclasses.asdict(cfg.gpu), "quick": quick, "paper_v100_ms_per_scene": 5.4,
    }
    write_json(result, out / "infer.json")  # the layouts are on disk before the executors run
    _plot(rows, out / "infer.png",
          f"batch {batch}, {cfg.raster.image_size} px, {result['machine']['processor']}")
    if cfg.model.arch == "parallelnet" and not args.skip_executors:
        result["executors"] = executor_comparison(cfg, batch, warmup, steps, repeats, train=False)
        print_executor_table(console, result["executors"], batch)
        write_json(result, out / "infer.json")
    console.print(f"wrote {out / 'infer.json'} and {out / 'infer.png'}")
    return result


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--preset", default="quick", help="config preset or TOML file of the benchmarked model"
    )
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override (repeatable)")
    parser.add_argument("--batch", type=int, default=0, help="scenes a batch (0: 100, the paper's)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5, help="timed batches a repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-world", type=int, default=0, help="largest W (0: the cores or GPUs available)")
    add_device_arguments(parser)
