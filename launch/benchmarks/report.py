"""``bench scaling``: every figure of the README's scaling paragraph from one run, into one folder.

    parallelnet bench scaling --out docs/results/bench      # about 5 minutes on an idle 2-core machine
    parallelnet bench scaling --quick --out /tmp/scaling    # a step or two of each (tests)

1. ``bench train --trace`` (the quick preset at its batch; every layout, the machine's capacity, the
   costs): ``train.json``, ``train.png``, ``trace/<layout>/trace-rank{r}.json`` and ``step.png`` (the
   README's chart is ``trace/branch-x2-m1/step.png``);
2. ``bench plan --from train.json`` with this machine's links: ``plan/plan.json`` (the validation);
3. ``bench plan --from train.json`` with NVLink within nodes of 8 and InfiniBand across them:
   ``plan-gpu-links/plan.json`` (this CPU's per-branch costs on GPU links: the shape of the curves, not
   GPU samples/s; a GPU's train.json gives those);
4. ``efficiency.md``: the table of every layout against one thread, the capacity and the fan-in bound,
   the goal's verdict, the validation and the predictions at 4, 8, 16 and 64 ranks.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_text


def _namespace(add: Callable[[Any], None], argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="")
    add(parser)
    return parser.parse_args(argv)


def goal(rows: list[dict[str, Any]]) -> str:
    """The issue's goal on this CPU: branch-parallel over 2 ranks >= 0.9 of the capacity and ahead of DDP
    x2 and of one process at 2 threads (the best micro-batch count of the branch layouts)."""
    by = {r["label"]: r for r in rows}
    branch = [r for r in rows if r["layout"] == "branch" and r["world"] == 2]
    if not branch or "capacity" not in branch[0]:
        return "goal not measured (no branch-parallel x2 row with a capacity)"
    best = max(branch, key=lambda r: r["samples_per_s"])
    rivals = [by[k] for k in ("DDP x2", "single process, 2 threads") if k in by]
    ahead = all(best["samples_per_s"] > r["samples_per_s"] for r in rivals)
    met = best["of_capacity"] >= 0.9 and ahead
    return (f"goal {'met' if met else 'NOT met'}: {best['label']} at {best['of_capacity']:.2f} of the "
            f"capacity (>= 0.90), {'ahead of' if ahead else 'not ahead of'} "
            + ", ".join(f"{r['label']} ({r['samples_per_s']:.1f}/s)" for r in rivals))


def _fmt(x: float, spec: str) -> str:
    return "" if isinstance(x, float) and math.isnan(x) else format(x, spec)


def efficiency_markdown(train: dict[str, Any], plan: dict[str, Any], gpu_plan: dict[str, Any]) -> str:
    """The tables of ``efficiency.md`` (what the README quotes)."""
    m = train["machine"]
    lines = [f"Measured {m['date']} on {m['processor']} ({m['cores']} cores), torch {m['torch']}, load "
             f"average {m['load_avg']:.1f} at the start; global batch {train['batch']}; every layout, the "
             f"capacity and the costs timed in {train['repeats']} interleaved rounds of {train['steps']} "
             "steps (launch/benchmarks/rounds.py).", "",
             "| layout | cores | samples/s (min..max) | vs 1 thread | capacity | of capacity | fan-in bound "
             "| of bound |", "|---|---|---|---|---|---|---|---|"]
    for r in train["rows"]:
        cap, of_cap = (_fmt(r.get(k, math.nan), ".2f") for k in ("capacity", "of_capacity"))
        lines.append(f"| {r['label']} | {r['world'] * r['threads']} | {r['samples_per_s']:.1f} "
                     f"({r['min']:.1f}..{r['max']:.1f}) | {r['speedup']:.2f}x | {cap}x | {of_cap} "
                     f"| {_fmt(r['bound'], '.2f')} | {_fmt(r.get('of_bound', math.nan), '.2f')} |")
    lines += ["", goal(train["rows"]), "", "| plan validation | predicted | measured | error |",
              "|---|---|---|---|"]
    lines += [f"| {v['label']} | {v['predicted_samples_per_s']:.1f} | {v['measured_samples_per_s']:.1f} "
              f"| {100 * v['relative_error']:+.0f}% |" for v in plan["validation"]]
    lines += ["", "| W (NVLink x8 / InfiniBand, this CPU's costs) | layout | predicted samples/s | why |",
              "|---|---|---|---|"]
    lines += [f"| {b['world_size']} | {b['layout']} | {b['predicted_samples_per_s']:.0f} | {b['why']} |"
              for b in gpu_plan["best"] if b["world_size"] in (1, 4, 8, 16, 64)]
    return "\n".join(lines) + "\n"


def run_scaling_report(args: Any) -> dict[str, Any]:
    """``bench scaling``: -> ``{"train": ..., "plan": ..., "gpu_plan": ...}`` (also written to ``--out``)."""
    from launch.benchmarks import plan as plan_mod
    from launch.benchmarks import train as train_mod

    out = Path(args.out)
    quick = ["--quick"] if args.quick else []
    train = train_mod.run_train_benchmark(_namespace(train_mod.add_arguments, [
        *quick, "--out", str(out), "--trace", str(out / "trace"), "--skip-executors"]))
    src = str(out / "train.json")
    plan = plan_mod.run_plan_command(_namespace(plan_mod.add_arguments, [
        "--from", src, "--gpus", "16", "--out", str(out / "plan")]))
    gpu_plan = plan_mod.run_plan_command(_namespace(plan_mod.add_arguments, [
        "--from", src, "--gpus", "64", "--out", str(out / "plan-gpu-links"), "--batch", str(args.plan_batch),
        "--independent-ranks", "--set", "link.intra=nvlink", "--set", "link.inter=infiniband",
        "--set", "link.gpus_per_node=8"]))
    text = efficiency_markdown(train, plan, gpu_plan)
    atomic_write_text(out / "efficiency.md", text)
    print(text)
    return {"train": train, "plan": plan, "gpu_plan": gpu_plan}


def add_arguments(parser: Any) -> None:
    parser.add_argument("--plan-batch", type=int, default=256,
                        help="global batch of the GPU-link predictions (every replica needs samples)")
