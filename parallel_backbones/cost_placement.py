"""Placement by cost: each branch's measured forward + backward, assigned to rows so the slowest rank's
load is smallest (the fusion's cost counted on row 0 when it shares that row).

    costs, fusion = measure_costs(model, batch, loss_fn, device)     # seconds, on a copy of the model
    rows = assign_rows(costs, fusion, n_rows=2, dedicated_fusion=False)   # e.g. [(1, 2), (0,)]

The assignment is exact (a branch-and-bound search) for up to ``EXACT_MAX`` branches and
longest-processing-time-first beyond (within 4/3 of the optimum). The rule: ``docs/runner.md``.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from parallel_backbones.batch import call_branch, to_device

EXACT_MAX = 12


def _flat(x: Any) -> list[Tensor]:
    if isinstance(x, Tensor):
        return [x]
    values = x.values() if isinstance(x, dict) else x if isinstance(x, tuple | list) else ()
    return [t for v in values for t in _flat(v)]


def _timed(fn: Callable[[], None], device: torch.device, repeats: int) -> float:
    """Median seconds of ``repeats`` calls of ``fn`` after one untimed call."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def measure_costs(model: nn.Module, batch: Any, loss_fn: Callable[[Any, Any], Any] | None,
                  device: torch.device, repeats: int = 2) -> tuple[list[float], float]:
    """Seconds of each branch's forward + backward on ``batch`` and of ``fuse`` + ``loss_fn`` forward +
    backward, measured on a copy of ``model`` on ``device`` (the model, its statistics and the RNG are left
    as they were). -> (per-branch costs, fusion cost)."""
    work = copy.deepcopy(model).to(device)
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        inputs = model.branch_inputs(batch)
        costs, outputs = [], []
        for branch, x in zip(work.branches, inputs, strict=True):
            x = to_device(x, device)

            def fwd_bwd(branch: nn.Module = branch, x: Any = x) -> None:
                out = call_branch(branch, x)
                sum(t.float().sum() for t in _flat(out)).backward()

            costs.append(_timed(fwd_bwd, device, repeats))
            with torch.no_grad():
                outputs.append(call_branch(branch, x))

        def fusion() -> None:
            outs = [_leaf(o) for o in outputs]
            pred = work.fuse(outs, batch)
            res = loss_fn(pred, batch) if loss_fn is not None else sum(t.float().sum() for t in _flat(pred))
            (res[0] if isinstance(res, tuple) else res).backward()

        fusion_cost = _timed(fusion, device, repeats)
    return costs, fusion_cost


def _leaf(x: Any) -> Any:
    """``x`` with every tensor a fresh leaf that requires grad (what the fusion rank receives)."""
    if isinstance(x, Tensor):
        return x.detach().requires_grad_()
    if isinstance(x, dict):
        return {k: _leaf(v) for k, v in x.items()}
    if isinstance(x, tuple) and hasattr(type(x), "_fields"):
        return type(x)(*(_leaf(v) for v in x))
    if isinstance(x, tuple | list):
        return type(x)(_leaf(v) for v in x)
    return x


def row_loads(rows: Sequence[Sequence[int]], costs: Sequence[float], fusion: float,
              dedicated_fusion: bool) -> list[float]:
    """Each branch row's load (its branches' costs, plus the fusion's on row 0 unless dedicated)."""
    loads = [sum(costs[i] for i in row) for row in rows]
    if not dedicated_fusion and loads:
        loads[0] += fusion
    return loads


def assign_rows(costs: Sequence[float], fusion: float, n_rows: int, dedicated_fusion: bool = False
                ) -> list[tuple[int, ...]]:
    """``n_rows`` non-empty rows of branch indices minimising the largest row load (:func:`row_loads`)."""
    n = len(costs)
    order = sorted(range(n), key=lambda i: (-costs[i], i))
    if n > EXACT_MAX:
        rows: list[list[int]] = [[] for _ in range(n_rows)]
        loads = row_loads(rows, costs, fusion, dedicated_fusion)
        for k, i in enumerate(order):
            empty = [r for r in range(n_rows) if not rows[r]]
            r = empty[0] if len(empty) >= n - k else min(range(n_rows), key=lambda r: (loads[r], r))
            rows[r].append(i)
            loads[r] += costs[i]
        return [tuple(sorted(r)) for r in rows]
    best: dict[str, Any] = {"load": float("inf"), "rows": None}
    start = [fusion if (r == 0 and not dedicated_fusion) else 0.0 for r in range(n_rows)]
    _search(order, costs, 0, [[] for _ in range(n_rows)], start, best)
    return [tuple(sorted(r)) for r in best["rows"]]


def _search(order: list[int], costs: Sequence[float], k: int, rows: list[list[int]], loads: list[float],
            best: dict[str, Any]) -> None:
    if max(loads) >= best["load"]:
        return
    empty = [r for r, row in enumerate(rows) if not row]
    if len(empty) > len(order) - k:
        return
    if k == len(order):
        best["load"], best["rows"] = max(loads), [list(r) for r in rows]
        return
    i, tried_empty = order[k], False
    for r in range(len(rows)):
        if not rows[r] and r != 0:  # empty rows other than row 0 are interchangeable
            if tried_empty:
                continue
            tried_empty = True
        rows[r].append(i)
        loads[r] += costs[i]
        _search(order, costs, k + 1, rows, loads, best)
        loads[r] -= costs[i]
        rows[r].pop()


__all__ = ["EXACT_MAX", "assign_rows", "measure_costs", "row_loads"]
