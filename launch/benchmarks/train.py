"""Strong scaling of training throughput: single process, DDP, branch-parallel (m = 1, 2, 4), hybrid.

    python launch/bench.py train                # the quick preset's model, global batch 32
    python launch/bench.py train --quick        # a step or two of each layout (for tests)

Every layout trains the same model (``--preset`` + ``--set`` overrides) at the same **global** batch on
the same synthetic batch (random uint8 rasters: data loading and rasterization are excluded, they are
benchmarked by ``bench raster``), at 1 intra-op thread a rank on CPU (the single process at 1 thread and
at all cores). Every layout is built once; after ``--warmup`` steps, ``--repeats`` rounds each time
``--steps`` steps of every layout in turn (``launch.benchmarks.rounds``: A B C, then C B A, so the
machine's drift lands on every layout alike); samples/s is the global batch over the median step time of
a round, reported as the median over rounds with the min..max spread.

Timed in the same rounds, between the layouts' steps: the machine's capacity (``W`` single-thread
processes doing one branch's work at once against one alone, ``launch.benchmarks.capacity``) and, at 1
thread, each branch's forward+backward (``T_b`` their mean) on the global batch and the fusion + loss's
(``T_f``) (``launch.benchmarks.costs``), the inputs of ``bench plan`` and of the ideal bound of the
fan-in for ``W`` ranks, ``(N T_b + T_f) / (ceil(N / W) T_b + T_f)`` (for ``W = N`` the issue's
``(N T_b + T_f) / (T_b + T_f)``).

Last, the branch-executor comparison (``executor_comparison``: sequential / streams / batched in one
process on ``--device``). On CUDA every step is timed with CUDA events and the ``[gpu]`` settings apply
to the single-process and DDP layouts (docs/gpu.md).
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from data.atomic import atomic_path
from launch.benchmarks.costs import stages_of
from launch.benchmarks.executors import executor_comparison, print_executor_table
from launch.benchmarks.harness import (
    BenchSpec,
    Layout,
    add_device_arguments,
    device_of,
    machine,
    make_config,
    summarize,
    synthetic_batch,
    write_json,
)
from launch.benchmarks.rounds import Rounds, run_rounds
from launch.training.build import model_for_data, seed_everything
from parallel_backbones.distributed import available_cores


def _family(lay: Layout) -> str:
    """``single1`` (1 thread), ``singleN`` (all cores), ``ddp``, ``branch`` or ``hybrid``."""
    if lay.name == "single":
        return "single1" if lay.threads == 1 else "singleN"
    return lay.name


def layouts(n_branches: int, max_world: int, cores: int, micro: list[int], gpus: int = 0) -> list[Layout]:
    """The layouts of the strong-scaling sweep for ``W = 1..max_world``."""
    from parallel_backbones.placement import Placement, PlacementError

    out = [Layout("single", 1, 1)]
    if cores > 1 and not gpus:
        out.append(Layout("single", 1, cores))
    for w in range(2, max_world + 1):
        out.append(Layout("ddp", w, 1))
        try:
            Placement.from_world(n_branches, w)
            out += [Layout("branch", w, 1, m) for m in micro]
        except PlacementError:
            pass
        for dp in range(2, w):
            if w % dp == 0 and 2 <= w // dp <= n_branches:
                out.append(Layout("hybrid", w, 1, 1, dp))
    return out


def _plot(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    families: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        key = r["layout"] if r["layout"] != "branch" else f"branch m={r['micro_batches']}"
        if r["layout"] == "single":
            key = f"single {r['threads']}t"
        families.setdefault(key, []).append(r)
    for key, rs in families.items():
        rs = sorted(rs, key=lambda r: r["world"])
        xs = [r["world"] * r["threads"] for r in rs]
        ys = [r["samples_per_s"] for r in rs]
        err = [[r["samples_per_s"] - r["min"] for r in rs], [r["max"] - r["samples_per_s"] for r in rs]]
        ax.errorbar(
            xs, ys, yerr=err, marker="o", capsize=3, label=key, linestyle="-" if len(rs) > 1 else "none"
        )
    ax.set_xlabel("cores used (ranks x threads)")
    ax.set_ylabel("training samples / s")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _rows(todo: list[Layout], all_times: list[list[list[float]]], batch: int, n: int,
          stages: dict[str, float], loads: list[float]) -> list[dict[str, Any]]:
    """One row a layout: samples/s with its spread, the speed-up and efficiency against the first layout,
    the fan-in bound of the branch-parallel ones and the load average after it ran."""
    rows: list[dict[str, Any]] = []
    base = None
    for lay, times in zip(todo, all_times, strict=True):
        s = summarize(times, batch)
        if base is None:
            base = s["samples_per_s"]
        w_rows = lay.world // lay.dp
        held = math.ceil(n / w_rows) if lay.name in ("branch", "hybrid") else n
        bound = (n * stages["T_b"] + stages["T_f"]) / (held * stages["T_b"] + stages["T_f"])
        if "costs" in stages and lay.name == "branch":  # unequal branches: the slowest row's load
            bound = _cost_bound(lay, n, stages["costs"], stages["fusion"])
        rows.append({
            "load_avg_after": loads[len(rows)],
            "layout": lay.name,
            "label": lay.label,
            "world": lay.world,
            "threads": lay.threads,
            "micro_batches": lay.micro_batches,
            "dp": lay.dp,
            **s,
            "speedup": s["samples_per_s"] / base,
            "efficiency": s["samples_per_s"] / (lay.world * lay.threads * base),
            "bound": bound if lay.name in ("branch", "hybrid") else float("nan"),
            "placement": "cost" if lay.rows else "index",
            "rows": [list(r) for r in lay.rows] if lay.rows else None,
        })
    return rows


def _cost_bound(lay: Layout, n: int, costs: list[float], fusion: float) -> float:
    """(sum of the branch costs + the fusion's) / the slowest row's load, for ``lay``'s rows."""
    from parallel_backbones.cost_placement import row_loads
    from parallel_backbones.placement import Placement

    rows = lay.rows or Placement.index_rows(n, Placement.from_world(n, lay.world).branch_degree)
    return (sum(costs) + fusion) / max(row_loads(rows, costs, fusion, False))


def _scaling_table(rows: list[dict[str, Any]], batch: int) -> Any:
    from rich.table import Table

    table = Table(title=f"training strong scaling (global batch {batch})")
    for col in ("layout", "cores", "samples/s", "spread", "step ms", "speedup", "efficiency", "fan-in bound",
                "capacity", "of capacity", "of bound"):
        table.add_column(col, justify="right" if col != "layout" else "left")
    for r in rows:
        cap = ["", "", ""]
        if "capacity" in r:
            cap = [f"{r['capacity']:.2f}x", f"{r['of_capacity']:.2f}",
                   "" if math.isnan(r["of_bound"]) else f"{r['of_bound']:.2f}"]
        table.add_row(
            r["label"],
            str(r["world"] * r["threads"]),
            f"{r['samples_per_s']:.1f}",
            f"{r['min']:.1f}..{r['max']:.1f}",
            f"{r['step_ms']:.0f}",
            f"{r['speedup']:.2f}x",
            f"{r['efficiency']:.2f}",
            "" if math.isnan(r["bound"]) else f"{r['bound']:.2f}x",
            *cap,
        )
    return table


def slug(lay: Layout) -> str:
    """A folder name for a layout: ``single-1t``, ``ddp-x2``, ``branch-x2-m1``, ``hybrid-x4-dp2-m1``."""
    if lay.name == "single":
        return f"single-{lay.threads}t"
    if lay.name == "ddp":
        return f"ddp-x{lay.world}"
    dp = f"-dp{lay.dp}" if lay.name == "hybrid" else ""
    return f"{lay.name}-x{lay.world}{dp}-m{lay.micro_batches}"


def _capacity_worlds(args: Any, sw: _Sweep) -> tuple[int, ...]:
    """The core counts of the sweep the capacity is measured at (none on GPUs or with --skip-capacity)."""
    if args.skip_capacity or sw.gpus:
        return ()
    return tuple(sorted({lay.world * lay.threads for lay in sw.todo}))


def _capacity(cap: dict[int, dict[str, Any]], rows: list[dict[str, Any]],
              console: Any) -> dict[str, Any] | None:
    """The capacity measured in the layouts' rounds (empty: not measured), added to each row as
    ``capacity``, ``of_capacity`` (speed-up / capacity) and ``of_bound``."""
    if not cap:
        return None
    for r in rows:
        c = cap[r["world"] * r["threads"]]["capacity"]
        r["capacity"] = c
        r["of_capacity"] = r["speedup"] / c
        r["of_bound"] = r["speedup"] / r["bound"] if not math.isnan(r["bound"]) else float("nan")
    said = ", ".join(f"W={w}: {c['capacity']:.2f}x ({min(c['rounds']):.2f}..{max(c['rounds']):.2f})"
                     for w, c in sorted(cap.items()) if w > 1)
    console.print(f"machine capacity (W single-thread processes, one branch fwd+bwd each, in the layouts' "
                  f"rounds; median and spread over rounds): {said or 'W=1 only'}")
    return {str(w): c for w, c in cap.items()}


def _traces(args: Any, sw: _Sweep, console: Any) -> dict[str, Any] | None:
    """Gantt charts of the last traced step of every layout traced under ``--trace``, and each rank's
    breakdown of it."""
    if not args.trace:
        return None
    from launch.training.gantt import draw_gantt, load_trace, step_summary

    out: dict[str, Any] = {}
    for lay in sw.todo:
        folder = Path(args.trace) / slug(lay)
        traces = [load_trace(p) for p in sorted(folder.glob("trace-rank*.json"))]
        if not traces:
            continue
        step = args.trace_steps
        try:
            draw_gantt(traces, step, folder / "step.png", f"{lay.label}: step {step} of every rank "
                       f"(global batch {sw.batch}, {sw.cores} cores)")
            out[slug(lay)] = {"label": lay.label, "step": step, "ranks": step_summary(traces, step)}
        except (ValueError, KeyError) as e:  # a rank's trace short of the step: the timings stand
            out[slug(lay)] = {"label": lay.label, "error": f"{type(e).__name__}: {e}"}
            continue
        console.print(f"trace of {lay.label}: {folder}/trace-rank*.json, {folder / 'step.png'}")
    console.print(_trace_table(out))
    return out


def _trace_table(traces: dict[str, Any]) -> Any:
    """Where a traced step's time went, a rank a row (ms)."""
    from rich.table import Table

    cols = ("step", "forward", "backward", "fusion", "loss", "wait", "send", "collective", "optimizer",
            "idle")
    table = Table(title="one traced step, ms a rank (idle: inside the step, no span)")
    table.add_column("layout / rank")
    for col in cols:
        table.add_column(col, justify="right")
    for rec in traces.values():
        for r in rec.get("ranks", []):
            table.add_row(f"{rec['label']} / {r['rank']}", *(f"{r[f'{c}_ms']:.1f}" for c in cols))
    return table


@dataclass
class _Sweep:
    """What ``bench train`` measures: the config, the global batch, the step counts and the layouts."""

    cfg: Any
    batch: int
    warmup: int
    steps: int
    repeats: int
    cores: int
    gpus: int
    todo: list[Layout]
    costs: tuple[list[float], float] | None = None  # measured per-branch and fusion seconds (--placement)


def _sweep(args: Any) -> _Sweep:
    quick = bool(args.quick)
    cfg = make_config(args.preset, list(args.set or []), quick, args.device)
    batch = args.batch or (4 if quick else cfg.train.batch_size)
    warmup, steps, repeats = (1, 2, 1) if quick else (args.warmup, args.steps, args.repeats)
    cores = available_cores()
    gpus = torch.cuda.device_count() if cfg.train.device != "cpu" and torch.cuda.is_available() else 0
    max_world = args.max_world or (gpus or cores)
    micro = [int(m) for m in (args.micro_batches or "1,2,4").split(",")]
    if quick:
        micro = micro[:2]
        max_world = min(max_world, 2)
    only = {x.strip() for x in args.only.split(",") if x.strip()}
    if quick and not only:  # the all-cores single process is the same code path as 1 thread
        only = {"single1", "ddp", "branch", "hybrid"}
    todo = [
        lay
        for lay in layouts(len(cfg.model.branch_layers), max_world, cores, micro, gpus)
        if batch >= lay.world and (not only or _family(lay) in only)
    ]
    costs = None
    if "auto" in {x.strip() for x in getattr(args, "placement", "index").split(",")}:
        costs, todo = _with_cost_placement(cfg, batch, todo)
    return _Sweep(cfg, batch, warmup, steps, repeats, cores, gpus, todo, costs)


def _with_cost_placement(cfg: Any, batch: int, todo: list[Layout]
                         ) -> tuple[tuple[list[float], float], list[Layout]]:
    """Each branch's and the fusion's forward + backward on the benchmark batch (1 thread, measured once
    here, as ``pb.distribute``'s rank 0 would), and every branch-parallel layout twice: by index and by
    cost (``parallel_backbones.cost_placement``; docs/runner.md)."""
    from parallel_backbones.cost_placement import assign_rows
    from parallel_backbones.cost_placement import measure_costs as measure_branch_costs
    from parallel_backbones.placement import Placement

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seed_everything(cfg.train.seed)
        model = model_for_data(cfg, None)
        data = synthetic_batch(cfg, batch)
        costs = measure_branch_costs(model, {"images": data["images"], "state": data["state"]}, None,
                              device_of(cfg))
    finally:
        torch.set_num_threads(threads)
    out: list[Layout] = []
    for lay in todo:
        out.append(lay)
        if lay.name == "branch":
            p = Placement.from_world(len(cfg.model.branch_layers), lay.world)
            rows = tuple(assign_rows(costs[0], costs[1], p.branch_degree))
            out.append(dataclasses.replace(lay, rows=rows))
    return costs, out


def _stages(costs: dict[str, Any], sw: _Sweep) -> dict[str, Any]:
    """``T_b`` and ``T_f`` of the measured costs, and under ``--placement auto`` the cost placement's
    own per-branch and fusion seconds (the bound of a layout placed by cost)."""
    stages: dict[str, Any] = dict(stages_of(costs))
    if sw.costs is not None:
        stages.update(costs=sw.costs[0], fusion=sw.costs[1])
    return stages


def run_train_benchmark(args: Any) -> dict[str, Any]:
    """``bench train``: runs the sweep, prints the table, writes JSON and PNG to ``args.out``."""
    from rich.console import Console

    console = Console(width=max(120, Console().width))
    sw = _sweep(args)
    cfg, batch, n = sw.cfg, sw.batch, len(sw.cfg.model.branch_layers)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    console.print(f"[bold]train benchmark[/]: {n} branches, {cfg.raster.image_size} px, width "
                  f"{cfg.model.width_mult}, global batch {batch}; {sw.warmup} warm-up + {sw.repeats} x "
                  f"{sw.steps} timed steps of every layout in turn; {sw.cores} core(s)"
                  f"{f', {sw.gpus} GPU(s)' if sw.gpus else ''}")
    started = machine()  # the date and load average when the benchmark started (efficiency.md's)
    if sw.costs is not None:  # --placement auto: what the cost placement measured
        console.print("measured forward+backward per branch (ms): " + ", ".join(
            f"{name} {1e3 * c:.1f}" for name, c in zip(cfg.model.branch_layers, sw.costs[0], strict=True))
            + f"; fusion {1e3 * sw.costs[1]:.1f}")
    loads: list[float] = []
    extra = {"trace": "", "trace_steps": args.trace_steps}
    worlds = _capacity_worlds(args, sw)
    res = run_rounds(Rounds(
        [BenchSpec(cfg, lay, batch, sw.warmup, sw.steps, sw.repeats,
                   extra={**extra, "trace": str(Path(args.trace) / slug(lay)) if args.trace else ""})
         for lay in sw.todo], capacity=worlds, costs=True, allreduce=bool(worlds)),
        lambda msg: (
            loads.append(os.getloadavg()[0]),
            console.print(f"  {msg}  (load average {loads[-1]:.1f})"),
        ),
    )
    all_times, costs = res.times, res.costs
    assert costs is not None  # asked for
    stages = _stages(costs, sw)
    rows = _rows(sw.todo, all_times, batch, n, stages, loads)
    capacity = _capacity(res.capacity, rows, console)
    console.print(_scaling_table(rows, batch))
    bound_n = (n * stages["T_b"] + stages["T_f"]) / (stages["T_b"] + stages["T_f"])
    console.print(
        f"T_b = {1000 * stages['T_b']:.1f} ms (one branch fwd+bwd, batch {batch}, 1 thread), "
        f"T_f = {1000 * stages['T_f']:.1f} ms (fusion + loss); bound at W = N = {n}: {bound_n:.2f}x"
    )
    result = {
        "benchmark": "train", "machine": {**started, "load_avg_end": os.getloadavg()[0]},
        "config": cfg.to_dict(), "batch": batch,
        "warmup": sw.warmup, "steps": sw.steps, "repeats": sw.repeats, "stages": stages,
        "bound_at_N": bound_n, "costs": costs,
        "rows": rows, "capacity": capacity, "executors": None, "gpu_settings": dataclasses.asdict(cfg.gpu),
        "quick": bool(args.quick), "trace": _traces(args, sw, console),
    }
    write_json(result, out / "train.json")  # the layouts are on disk before the executors run
    _plot(rows, out / "train.png", f"{n} branches, {cfg.raster.image_size} px, batch {batch}, "
          f"{result['machine']['processor']} ({sw.cores} cores)")
    if cfg.model.arch == "parallelnet" and not args.skip_executors:
        result["executors"] = executor_comparison(cfg, batch, sw.warmup, sw.steps, sw.repeats, train=True)
        print_executor_table(console, result["executors"], batch)
        write_json(result, out / "train.json")
    console.print(f"wrote {out / 'train.json'} and {out / 'train.png'}")
    return result


def add_arguments(parser: Any) -> None:
    parser.add_argument(
        "--preset", default="quick", help="config preset or TOML file of the benchmarked model"
    )
    parser.add_argument("--set", action="append", metavar="KEY=VALUE", help="config override (repeatable)")
    parser.add_argument(
        "--batch", type=int, default=0, help="global batch (0: the config's train.batch_size)"
    )
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--steps", type=int, default=6, help="timed steps of each layout a round")
    parser.add_argument("--repeats", type=int, default=6,
                        help="rounds, every layout in turn (A B C, then C B A: an even count cancels a "
                             "linear drift)")
    parser.add_argument("--max-world", type=int, default=0, help="largest W (0: the cores or GPUs available)")
    parser.add_argument("--micro-batches", default="1,2,4", help="m values of the branch-parallel layouts")
    parser.add_argument("--placement", default="index",
                        help="index, or index,auto: each branch-parallel layout also placed by measured "
                             "cost (docs/runner.md), e.g. with --set 'model.branch_layers=[\"history\", "
                             "\"agents\", \"drivable\"]' --max-world 2")
    add_device_arguments(parser)
    parser.add_argument("--trace", default="", metavar="DIR",
                        help="also record --trace-steps steps of every layout on every rank: DIR/<layout>/"
                        "trace-rank{r}.json (Chrome trace: Perfetto, chrome://tracing) and step.png")
    parser.add_argument("--trace-steps", type=int, default=3,
                        help="steps traced per layout (the last is drawn)")
    parser.add_argument("--skip-capacity", action="store_true",
                        help="do not measure the machine's capacity (W independent single-thread processes)")
    parser.add_argument(
        "--only",
        default="",
        help="comma list of layout families to run: single1, singleN, ddp, branch, hybrid (default: all)",
    )
