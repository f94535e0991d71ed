"""``bench plan``: predicted training samples/s of every layout at W = 1..--gpus, from measured costs.

    parallelnet bench plan --gpus 64 --from report/bench/train.json --out report/plan
    parallelnet bench plan --gpus 16 --set link.intra=pcie --set link.inter_gbps=12.5 --from train.json

Inputs: ``train.json`` of ``bench train`` (its ``costs``: each branch's and the fusion's forward +
backward at B and B/2, the optimizer step, parameter and message sizes; its ``capacity`` on a CPU;
its measured rows, which the plan predicts too: ``validation``). Without ``--from`` the costs are
measured now (``--preset``, 1 thread) and nothing is validated. The link model defaults to NVLink
within a node of 8 GPUs and InfiniBand across nodes for GPU costs; for CPU costs the link that
train.json's ``capacity`` measured (gloo all-reduces idle and right after compute, ``measured_link``),
TCP loopback where it has none;
``--set link.intra=pcie|nvlink|loopback|ethernet|infiniband``, ``link.inter=...``,
``link.gpus_per_node=N``, ``link.intra_gbps=..``, ``link.intra_latency_us=..`` (and ``inter_``) override.
Writes ``DIR/plan.json`` (``rows``, ``best``, ``validation``, the inputs) and ``DIR/plan.png``; prints
the layout it would run at each W and why. The model: docs/distributed.md, "Planning a layout".
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from launch.benchmarks.harness import machine, write_json
from launch.benchmarks.plan_model import (
    Costs,
    LayoutPlan,
    LinkModel,
    layouts_at,
    row_blocks,
    samples_per_s,
)

TOLERANCE = 0.20  # the model is validated within this relative error on every measured layout


def link_of(sets: list[str], cpu: bool, cores: int, capacity: dict[str, Any] | None = None) -> LinkModel:
    """The link model: the defaults for CPU or GPU costs, then ``link.KEY=VALUE`` overrides. On a CPU
    whose ``capacity`` (train.json's) timed a gloo all-reduce, the link within the node is that
    measurement's (``measured_link``): the idle all-reduce's for messages, the one after compute for the
    gradient sync (``LinkModel.sync``), unless a ``link.intra*`` setting names another.

    :raises ValueError: a setting outside ``link.*`` or a value that is not a number / link name."""
    named = {"intra": "loopback" if cpu else "nvlink", "inter": "ethernet" if cpu else "infiniband"}
    per_node, numbers = cores if cpu else 8, {}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep or not key.startswith("link."):
            raise ValueError(f"--set {item!r}: bench plan takes link.KEY=VALUE (e.g. link.intra=pcie)")
        key = key[len("link."):]
        if key in named:
            named[key] = value
        elif key == "gpus_per_node":
            per_node = int(value)
        else:
            try:
                numbers[key] = float(value)
            except ValueError:
                raise ValueError(f"--set {item!r}: {value!r} is not a number") from None
    link = LinkModel.named(named["intra"], named["inter"], per_node, not cpu, **numbers)
    idle, busy = (measured_link(capacity, key) for key in ("idle", "after_compute"))
    if not cpu or idle is None or any(item.startswith("link.intra") for item in sets):
        return link
    return dataclasses.replace(link, intra_bw=idle[0], intra_lat=idle[1], names=("measured", link.names[1]),
                               sync=busy)


def measured_link(capacity: dict[str, Any] | None, key: str = "idle") -> tuple[float, float] | None:
    """``(bandwidth bytes/s, latency s)`` from the ``key`` all-reduce times (``idle`` or
    ``after_compute``, ``launch.benchmarks.capacity``) of the largest ``W`` that has them, solving the
    ring formula ``A_d(n) = 2 (d - 1) lat + 2 (d - 1) n / (d bw)`` through its two sizes (a negative
    intercept: latency 0; no growth with the size: infinite bandwidth); ``None``: none measured."""
    timed = [(int(w), c["allreduce"]) for w, c in (capacity or {}).items() if key in c.get("allreduce", {})]
    if not timed:
        return None
    d, ar = max(timed, key=lambda x: x[0])
    (n1, n2), (t1, t2) = ar["bytes"][:2], [ms / 1000 for ms in ar[key][:2]]
    slope = (t1 - t2) / (n1 - n2) if n1 != n2 else 0.0
    bw = 2 * (d - 1) / (d * slope) if slope > 0 else float("inf")
    lat = max(t1 - slope * n1, 0.0) / (2 * (d - 1))
    return bw, lat


def slowdown_of(result: dict[str, Any], cpu: bool) -> Any:
    """``W -> W / min(capacity(W), W)`` from the run's capacity (CPU), clamped at the largest W measured;
    a capacity above ``W`` (W single-thread processes faster than W times one: the machine drifted
    between the measurements of ``t(1)`` and ``t(W)``) counts as ``W``, never a speed-up of the costs."""
    cap = {int(w): min(c["capacity"], int(w)) for w, c in (result.get("capacity") or {}).items()}
    if not cpu or not cap:
        return lambda w: 1.0
    top = max(cap)
    return lambda w: w / cap[w] if w in cap else w / cap[top]


def measured_plan(row: dict[str, Any]) -> LayoutPlan | None:
    """The plan of a ``bench train`` row (``None``: a multi-thread single process, not modelled)."""
    if row["layout"] == "single":
        return LayoutPlan(0, 1) if row["threads"] == 1 else None
    if row["layout"] == "ddp":
        return LayoutPlan(0, row["world"])
    dp = row.get("dp", 1)
    return LayoutPlan(row["world"] // dp, dp, row["micro_batches"])


def validate(result: dict[str, Any], costs: Costs, link: LinkModel, slow: Any) -> list[dict[str, Any]]:
    """Predicted vs measured samples/s of every row of ``bench train`` that the model covers."""
    out = []
    for row in result.get("rows", []):
        plan = measured_plan(row)
        if plan is None:
            continue
        pred = samples_per_s(plan, costs, link, result["batch"], slow(plan.world))
        err = pred / row["samples_per_s"] - 1
        out.append({"layout": plan.name, "label": row["label"], "world_size": plan.world,
                    "micro_batches": plan.micro, "predicted_samples_per_s": pred,
                    "measured_samples_per_s": row["samples_per_s"], "relative_error": err,
                    "within_tolerance": abs(err) <= TOLERANCE})
    return out


def _why(best: tuple[float, LayoutPlan], ranked: list[tuple[float, LayoutPlan]], n: int) -> str:
    sps, p = best
    if len(ranked) < 2:
        return "the only layout"
    nxt = ranked[1]
    if p.rows == 0:
        shape = "every rank holds the whole model"
    else:
        heaviest = max(len(b) for b in row_blocks(n, p.rows))
        shape = f"{heaviest} branch(es) on the busiest rank"
    return f"{shape}; next: {nxt[1].name} {nxt[0]:.0f}/s ({100 * (1 - nxt[0] / sps):.0f}% slower)"


def predict(costs: Costs, link: LinkModel, batch: int, gpus: int, micro: tuple[int, ...],
            slow: Any) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """``(rows, best)``: every layout at every ``W`` and the fastest one a ``W`` with the reason."""
    n = len(costs.branches)
    rows, best = [], []
    for w in range(1, gpus + 1):
        ranked = sorted(((samples_per_s(p, costs, link, batch, slow(w)), p)
                         for p in layouts_at(w, n, micro, batch)), key=lambda x: -x[0])
        for sps, p in ranked:
            rows.append({"world_size": w, "layout": p.name, "branch_rows": p.rows, "dp": p.dp,
                         "dedicated_fusion": p.dedicated, "micro_batches": p.micro,
                         "predicted_samples_per_s": sps})
        if ranked:
            best.append({"world_size": w, "layout": ranked[0][1].name,
                         "predicted_samples_per_s": ranked[0][0], "why": _why(ranked[0], ranked, n)})
    return rows, best


def _inputs(args: Any) -> dict[str, Any]:
    if args.from_json:
        path = Path(args.from_json)
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"--from {path}: cannot read a bench train result ({e})") from None
        if "costs" not in result:
            raise ValueError(f"--from {path}: no 'costs' in it; rerun `parallelnet bench train` (this "
                             "version records them)")
        return result
    from launch.benchmarks.costs import measure_costs
    from launch.benchmarks.harness import make_config

    cfg = make_config(args.preset, [], bool(args.quick), args.device)
    batch = args.batch or (4 if args.quick else cfg.train.batch_size)
    steps = (1, 2) if args.quick else (3, 5)
    return {"batch": batch, "costs": measure_costs(cfg, batch, *steps), "rows": [], "machine": machine()}


def _plot(rows: list[dict[str, Any]], validation: list[dict[str, Any]], path: Path, title: str,
          n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from data.atomic import atomic_path

    fig, ax = plt.subplots(figsize=(8, 5))
    curves: dict[str, dict[int, float]] = {}
    for r in rows:
        if r["branch_rows"] == 0:
            key = "DDP (whole model a rank)"
        elif r["branch_rows"] == n:
            fusion = " + fusion rank" if r["dedicated_fusion"] else ""
            key = f"{n} branch rows{fusion} x dp, m={r['micro_batches']}"
        else:
            continue
        cur = curves.setdefault(key, {})
        cur[r["world_size"]] = max(cur.get(r["world_size"], 0.0), r["predicted_samples_per_s"])
    best: dict[int, float] = {}
    for r in rows:
        best[r["world_size"]] = max(best.get(r["world_size"], 0.0), r["predicted_samples_per_s"])
    ax.scatter(sorted(best), [best[w] for w in sorted(best)], color="black", s=40, alpha=0.25, zorder=1,
               label="best layout at each W (any rows x dp)")
    for key, cur in sorted(curves.items()):
        ax.plot(sorted(cur), [cur[w] for w in sorted(cur)], marker="o", ms=3, label=key)
    for v in validation:
        ax.scatter([v["world_size"]], [v["measured_samples_per_s"]], marker="x", color="red", zorder=5)
    if validation:
        ax.scatter([], [], marker="x", color="red", label="measured (bench train)")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("ranks (GPUs) W")
    ax.set_ylabel("predicted training samples / s")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _print(console: Any, best: list[dict[str, Any]], validation: list[dict[str, Any]]) -> None:
    from rich.table import Table

    table = Table(title="the layout the plan would run at each W")
    for col in ("W", "layout", "samples/s", "why"):
        table.add_column(col, justify="right" if col in ("W", "samples/s") else "left")
    for b in best:
        table.add_row(str(b["world_size"]), b["layout"], f"{b['predicted_samples_per_s']:.1f}", b["why"])
    console.print(table)
    if validation:
        table = Table(title=f"validation: predicted vs measured (tolerance {TOLERANCE:.0%})")
        for col in ("layout", "predicted", "measured", "error"):
            table.add_column(col, justify="left" if col == "layout" else "right")
        for v in validation:
            flag = "" if v["within_tolerance"] else " (!)"
            table.add_row(v["label"], f"{v['predicted_samples_per_s']:.1f}",
                          f"{v['measured_samples_per_s']:.1f}", f"{100 * v['relative_error']:+.0f}%{flag}")
        console.print(table)


def _notes(result: dict[str, Any], cpu: bool, args: Any) -> list[str]:
    """What the predictions assume that a reader could miss."""
    notes = []
    if cpu and not args.independent_ranks and not result.get("capacity"):
        notes.append("costs measured on a CPU without its capacity: every rank is counted as a core of its "
                     "own (run bench train and plan --from its train.json for this machine's capacity)")
    if cpu and args.independent_ranks:
        notes.append("CPU costs on independent ranks: the shape of the curves, not any GPU's samples/s")
    if cpu and not args.independent_ranks and result.get("capacity"):
        top = max(int(w) for w in result["capacity"])
        notes.append(f"capacity measured up to W = {top}; beyond it taken as flat (more ranks than cores "
                     "give nothing)")
    return notes


def run_plan_command(args: Any) -> dict[str, Any]:
    """``bench plan``: -> the ``plan.json`` document (also written to ``--out``).

    :raises BenchmarkError: unreadable inputs or link settings."""
    from rich.console import Console

    from launch.benchmarks import BenchmarkError

    try:
        result = _inputs(args)
        cpu = str(result["costs"]["device"]).startswith("cpu")
        link = link_of(list(args.set or []), cpu, int(result.get("machine", {}).get("cores", 1)),
                       result.get("capacity"))
    except ValueError as e:
        raise BenchmarkError(str(e)) from None
    costs, batch = Costs.of(result["costs"]), int(args.batch or result["batch"])
    micro = tuple(int(m) for m in args.micro_batches.split(","))
    slow = slowdown_of(result, cpu and not args.independent_ranks)
    rows, best = predict(costs, link, batch, args.gpus, micro, slow)
    validation = validate(result, costs, link, slow) if batch == result["batch"] else []
    doc = {"benchmark": "plan", "machine": machine(), "inputs_machine": result.get("machine"),
           "batch": batch, "link": link.as_dict(),
           "costs_device": result["costs"]["device"], "rows": rows, "best": best, "validation": validation,
           "notes": _notes(result, cpu, args)}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(doc, out / "plan.json")
    src = result.get("machine", {}).get("gpu") or result.get("machine", {}).get("processor", "?")
    title = (f"predicted from costs measured on {src} ({result['costs']['device']}), global batch {batch}; "
             f"links {link.names[0]} / {link.names[1]}, {link.gpus_per_node} a node")
    _plot(rows, validation, out / "plan.png", title, len(costs.branches))
    console = Console(width=max(120, Console().width))
    _print(console, best, validation)
    for note in doc["notes"]:
        console.print(f"note: {note}")
    console.print(f"wrote {out / 'plan.json'} and {out / 'plan.png'}")
    return doc


def add_arguments(parser: Any) -> None:
    parser.add_argument("--gpus", type=int, default=64, help="predict W = 1 .. this many ranks")
    parser.add_argument("--from", dest="from_json", default="",
                        help="a bench train result (train.json): its costs, capacity and measured rows")
    parser.add_argument("--set", action="append", metavar="link.KEY=VALUE",
                        help="link model override (repeatable): link.intra, link.inter, link.gpus_per_node, "
                        "link.intra_gbps, link.intra_latency_us, link.inter_gbps, link.inter_latency_us")
    parser.add_argument("--batch", type=int, default=0, help="global batch (0: the measured one)")
    parser.add_argument("--micro-batches", default="1,2,4", help="m values of the fan-in layouts")
    parser.add_argument("--independent-ranks", action="store_true",
                        help="every rank a device of its own (no CPU capacity slowdown): GPUs from CPU costs")
    parser.add_argument("--preset", default="quick", help="without --from: the config preset to measure")
    parser.add_argument("--device", default="", help="without --from: cpu | cuda | auto")
