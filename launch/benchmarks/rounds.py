"""Interleaved rounds: every item of a benchmark (each layout, the machine's capacity, the plan's costs)
timed a little at a time, round after round, so that the machine's drift lands on every item alike.

    res = run_rounds(Rounds(specs, capacity=(1, 2), costs=True, allreduce=True))
    res.times[i]       # layout i: a list a round of its step seconds (rank 0)
    res.capacity[2]    # capacity.capacity_record(...), with "allreduce" (capacity.allreduce_record)
    res.costs          # the costs.measure_costs dict, its passes spread over the rounds

Every item is built and warmed up once (``warmup`` steps), then each of ``repeats`` rounds times
``steps`` steps of every item, after one untimed step (the caches the other items used), in the order
A B C in even rounds and C B A in odd ones (a drift linear in time lands on every item alike over two
rounds). The costs time ``ceil(steps / 2)`` passes of all their calls a round, with no untimed pass
(within a pass every call follows another call anyway).

Where items run: the layouts of ``W > 1`` ranks in one process group a world size
(``parallel_backbones.distributed.launch``); the single-process layouts, the capacity's lone process and
the costs on rank 0 of the smallest group, while its other ranks wait in a barrier (on a gloo group of
its own, under NCCL too: it takes no CPU, and waits up to ``TURN_WAIT_S``), or, with no group, in this
process. Every group also times the capacity's lone process, so that each ``W``'s capacity is a ratio
within its own rounds. All items stay built while the rounds run: the memory of every layout at once (a
few hundred MB at the quick preset).
"""

from __future__ import annotations

import datetime
import json
import math
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from launch.benchmarks.harness import BenchSpec, build_step, trace_or_note
from launch.training.build import resolve_device
from launch.training.gpu import StepTimer

TURN_WAIT_S = 3600.0  # how long a rank waits for the others' turns (a rank that fails ends the job at once)


@dataclass
class Rounds:
    """What one benchmark interleaves: ``layouts`` (their ``warmup``, ``steps`` and ``repeats`` are the
    first one's), the capacity at each W of ``capacity``, the plan's ``costs`` and, with ``allreduce``,
    the gloo all-reduce of the capacity's ranks after the rounds (``capacity.allreduce_work``)."""

    layouts: list[BenchSpec]
    capacity: tuple[int, ...] = ()
    costs: bool = False
    allreduce: bool = False


@dataclass
class RoundsResult:
    """``times[i]``: layout ``i``'s step seconds, a list a round (rank 0); ``capacity``: ``{W: record}``
    (``capacity.capacity_record``, with ``"allreduce"`` for ``W > 1`` when asked); ``costs``: the
    ``measure_costs`` dict (``None``: not asked)."""

    times: list[list[list[float]]]
    capacity: dict[int, dict[str, Any]] = field(default_factory=dict)
    costs: dict[str, Any] | None = None


@dataclass
class _Item:
    """One interleaved item: ``kind`` layout | capacity | costs, on ``world`` ranks (1: rank 0 alone)."""

    kind: str
    world: int
    threads: int
    spec: BenchSpec
    index: int = -1  # the layout's place in ``Rounds.layouts``


class _Runner:
    """An item built on this rank: its step, warmed up, timed round by round."""

    def __init__(self, item: _Item, device: torch.device) -> None:
        self.item, self.timer, self.times = item, StepTimer(device), []
        self.step: Callable[[], None] = lambda: None

    def warm(self, n: int) -> None:
        for _ in range(n):
            self.step()

    def round(self, steps: int) -> None:
        self.step()  # untimed: the caches and allocator the other items left
        self.times.append([self.timer.time(self.step) for _ in range(steps)])

    def result(self) -> Any:
        return self.times


class _LayoutRunner(_Runner):
    def __init__(self, item: _Item, device: torch.device) -> None:
        super().__init__(item, device)
        self.step, self.model = build_step(item.spec, device)


class _CapacityRunner(_Runner):
    def __init__(self, item: _Item, device: torch.device) -> None:
        from launch.benchmarks.capacity import branch_step

        super().__init__(item, device)
        self.step, self.param_bytes, _ = branch_step(item.spec.cfg, item.spec.batch)

    def result(self) -> Any:
        return [statistics.median(t) for t in self.times]

    def allreduce(self, warmup: int, steps: int) -> dict[str, Any]:
        from launch.benchmarks.capacity import allreduce_sizes, allreduce_work

        sizes = allreduce_sizes(self.param_bytes)
        base = statistics.median(t for r in self.times for t in r)
        return {"bytes": sizes, **allreduce_work(self.step, base, sizes, warmup, steps)}


class _CostRunner(_Runner):
    def __init__(self, item: _Item, device: torch.device) -> None:
        from launch.benchmarks.costs import CostCalls

        super().__init__(item, device)
        self.calls = CostCalls(item.spec.cfg, item.spec.batch)

    def warm(self, n: int) -> None:
        for _ in range(n):
            self.calls.untimed_pass()

    def round(self, steps: int) -> None:
        for _ in range(math.ceil(max(1, steps) / 2)):
            self.calls.timed_pass()

    def result(self) -> Any:
        return self.calls.record()


_RUNNERS = {"layout": _LayoutRunner, "capacity": _CapacityRunner, "costs": _CostRunner}


@contextmanager
def _threads(item: _Item, device: torch.device) -> Iterator[None]:
    """``item.threads`` intra-op threads on CPU (the capacity and the costs: 1 everywhere)."""
    if device.type != "cpu" and item.kind == "layout":
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(item.threads)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def interleave(turns: list[Callable[[], None]], repeats: int, sync: Callable[[], None] = lambda: None,
               done: Callable[[int], None] | None = None) -> None:
    """Each of ``turns`` once a round for ``repeats`` rounds: in order in even rounds, reversed in odd ones
    (A B C C B A ...: over two rounds a drift linear in time costs every turn alike); ``sync()`` before
    every turn (every rank of a group takes every turn, those without a part at once), ``done(r)`` after
    round ``r``."""
    for r in range(repeats):
        for i in range(len(turns)) if r % 2 == 0 else reversed(range(len(turns))):
            sync()
            turns[i]()
        if done is not None:
            done(r)


def _drive(items: list[_Item], device: torch.device, rank: int, barrier: Callable[[], None] | None,
           allreduce: bool) -> dict[str, Any]:
    """Build, warm, then time every item in rounds on this rank (a barrier before each item's turn); the
    traces asked for; the capacity's all-reduce. -> ``{"items": [result or None], "allreduce": ...}``."""
    sync = barrier or (lambda: None)
    first = items[0].spec
    runners: list[_Runner | None] = []
    for it in items:
        sync()
        run = _RUNNERS[it.kind](it, device) if rank < it.world else None
        if run is not None:
            with _threads(it, device):
                run.warm(first.warmup)
        runners.append(run)
    def turn(it: _Item, run: _Runner | None) -> Callable[[], None]:
        def timed() -> None:
            if run is not None:
                with _threads(it, device):
                    run.round(first.steps)
        return timed

    started = time.perf_counter()
    interleave([turn(it, run) for it, run in zip(items, runners, strict=True)], first.repeats, sync,
               lambda r: print(f"  round {r + 1}/{first.repeats} of {len(items)} items: "
                               f"{time.perf_counter() - started:.0f} s", flush=True)
               if rank == 0 and first.repeats > 1 else None)
    for it, run in zip(items, runners, strict=True):
        if it.kind == "layout" and it.spec.extra.get("trace"):
            sync()
            if isinstance(run, _LayoutRunner):
                with _threads(it, device):
                    trace_or_note(it.spec, run.model, run.step, device, barrier if it.world > 1 else None)
    out: dict[str, Any] = {"items": [run.result() if run else None for run in runners], "allreduce": None}
    wide = [run for it, run in zip(items, runners, strict=True) if it.kind == "capacity" and it.world > 1]
    if allreduce and wide and wide[0] is not None:
        sync()
        with _threads(wide[0].item, device):
            out["allreduce"] = wide[0].allreduce(first.warmup, first.steps)  # type: ignore[attr-defined]
    sync()
    return out


def _group_rank(items: list[_Item], allreduce: bool, cores: int, result: str) -> None:
    """Every rank of one group: ``_drive``, then rank 0 writes every rank's results to ``result``."""
    import torch.distributed as dist

    from parallel_backbones.distributed import init_distributed, shutdown_distributed

    cfg = items[0].spec.cfg
    env = init_distributed(cfg.dist.timeout_s, device=cfg.train.device, cores=cores, backend=cfg.dist.backend)
    try:  # the turns' barrier: a CPU group whose ranks may wait out rank 0's single-process turns
        turns = dist.new_group(backend="gloo", timeout=datetime.timedelta(
            seconds=max(cfg.dist.timeout_s, TURN_WAIT_S)))
        out = _drive(items, env.device, dist.get_rank(), lambda: dist.barrier(group=turns), allreduce)
        parts: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(parts, out)
        if dist.get_rank() == 0:
            Path(result).write_text(json.dumps(parts))
    finally:
        shutdown_distributed()


def _items(rounds: Rounds, world: int, home: bool) -> list[_Item]:
    """The items of the group of ``world`` ranks (``home``: the one that also runs the single-process
    layouts and the costs; ``world`` 1: this process)."""
    first = rounds.layouts[0]
    cap = [_Item("capacity", 1, 1, first)] if rounds.capacity else []
    out = [_Item("layout", 1, s.layout.threads, s, i) for i, s in enumerate(rounds.layouts)
           if home and s.layout.name == "single"]
    out += cap + ([_Item("costs", 1, 1, first)] if home and rounds.costs else [])
    out += [_Item("layout", world, s.layout.threads, s, i) for i, s in enumerate(rounds.layouts)
            if s.layout.name != "single" and s.layout.world == world]
    if world > 1 and world in rounds.capacity:
        out.append(_Item("capacity", world, 1, first))
    return out


def _collect(items: list[_Item], parts: list[dict[str, Any]], res: RoundsResult,
             times: dict[int, Any]) -> None:
    """One group's (or this process's) ``parts`` (a rank each) into ``res`` and ``times``."""
    from launch.benchmarks.capacity import allreduce_record, capacity_record

    got = parts[0]["items"]
    lone = next((got[j] for j, it in enumerate(items) if it.kind == "capacity" and it.world == 1), None)
    for j, it in enumerate(items):
        if it.kind == "layout":
            times[it.index] = got[j]
        elif it.kind == "costs":
            res.costs = got[j]
        elif it.world == 1 and 1 not in res.capacity:
            res.capacity[1] = capacity_record(got[j], [got[j]])
        elif it.world > 1:
            res.capacity[it.world] = capacity_record(lone, [p["items"][j] for p in parts])
            if parts[0]["allreduce"] is not None:
                res.capacity[it.world]["allreduce"] = allreduce_record([p["allreduce"] for p in parts])


def run_rounds(rounds: Rounds, report: Callable[[str], None] | None = None) -> RoundsResult:
    """Time every item of ``rounds`` (module docstring); ``report`` gets a line a layout once its group
    ran.

    :raises ValueError: no layouts, or layouts with different step counts."""
    specs = rounds.layouts
    if not specs:
        raise ValueError("run_rounds: no layouts to time")
    if len({(s.warmup, s.steps, s.repeats) for s in specs}) > 1:
        raise ValueError("run_rounds: every layout needs the same warmup, steps and repeats")
    from parallel_backbones.distributed import launch

    worlds = sorted({s.layout.world for s in specs if s.layout.name != "single"}
                    | {w for w in rounds.capacity if w > 1})
    res, times = RoundsResult([]), {}
    for k, world in enumerate(worlds or [1]):
        items = _items(rounds, world, k == 0)
        if world == 1:
            dev = resolve_device(specs[0].cfg.train.device)
            _collect(items, [_drive(items, dev, 0, None, False)], res, times)
        else:
            cores = max(it.threads * (world if it.world > 1 else 1) for it in items)
            with tempfile.TemporaryDirectory(prefix="parallelnet-bench-") as tmp:
                path = str(Path(tmp) / "result.json")
                launch(_group_rank, world, (items, rounds.allreduce, cores, path), cores=cores)
                _collect(items, json.loads(Path(path).read_text()), res, times)
        for it in items:
            if it.kind == "layout" and report is not None:
                report(f"{it.spec.layout.label}: median step {1000 * median_step(times[it.index]):.0f} ms")
    res.times = [times[i] for i in range(len(specs))]
    return res


def run_layouts(specs: list[BenchSpec],
                report: Callable[[str], None] | None = None) -> list[list[list[float]]]:
    """``run_rounds`` of the layouts alone: -> each layout's step seconds, a list a round."""
    return run_rounds(Rounds(specs), report).times


def median_step(times: list[list[float]]) -> float:
    """The median over rounds of each round's median step (seconds)."""
    return statistics.median(statistics.median(t) for t in times)
