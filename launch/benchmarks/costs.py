"""The measured inputs of the throughput model (``launch.benchmarks.plan``), at one thread on CPU.

    costs = measure_costs(cfg, batch, warmup, steps)
    costs["branches"][i]   # {"fwd_bwd_s": {"B": .., "B/2": .., "B/4": ..}, "fwd_s", "params", "width"}
    costs["fusion"]        # the fusion + loss forward + backward at B, B/2 and B/4, its parameters
    costs["optimizer_s"]   # one optimizer step over every parameter of the model

Each branch is timed on its own plane of the synthetic batch (branches may differ: widths, the
``history`` branch), at the global batch ``B``, at ``B/2`` and at ``B/4`` (the micro-batches of m = 1, 2,
4) so that the model can fit a cost ``a + k b`` a call through all three (a fixed part: launches and
Python, what makes small batches slow). Every call (each branch at each size, its forward alone, the
fusion at each size) is timed in rounds, one call each a round, after ``warmup`` untimed rounds of all
of them, and each keeps the median of its ``steps`` rounds: timed one after the other, with its own
warm-up, the first branch measured 112 ms and the same branch 93 ms moments later in the same process
(2026-12-25), so whichever call came first carried the process's warm-up. ``width`` is the floats a
sample that one branch's output puts on the wire (``parallel_backbones.wire.Layout``).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from typing import Any

import torch

from launch.benchmarks.harness import device_of, synthetic_batch
from launch.training.gpu import StepTimer


def _sizes(full: int) -> dict[str, int]:
    """The batch sizes a call is timed at: ``B``, ``B/2``, ``B/4`` (the micro-batches of m = 1, 2, 4;
    duplicates of a small ``B`` dropped)."""
    out: dict[str, int] = {}
    for key, b in (("B", full), ("B/2", max(1, full // 2)), ("B/4", max(1, full // 4))):
        if b not in out.values():
            out[key] = b
    return out


def _interleaved(calls: dict[tuple[Any, ...], Callable[[], None]], warmup: int, steps: int,
                 dev: torch.device) -> dict[tuple[Any, ...], float]:
    """The median seconds of every call, timed in ``steps`` rounds of one call each, after ``warmup``
    untimed rounds of all of them: the machine's drift (frequency, caches, the allocator's first
    batches, a neighbour's load) lands on every call alike instead of on whichever is timed first."""
    timer = StepTimer(dev)
    for _ in range(warmup):
        for fn in calls.values():
            fn()
    times: dict[tuple[Any, ...], list[float]] = {key: [] for key in calls}
    for _ in range(steps):
        for key, fn in calls.items():
            times[key].append(timer.time(fn))
    return {key: statistics.median(t) for key, t in times.items()}


def _branch_input(model: Any, data: dict[str, torch.Tensor], i: int, b: int | None = None) -> tuple[Any, ...]:
    """Branch ``i``'s ``(image, state)`` on the first ``b`` samples (all: ``None``): the model's own
    ``branch_inputs`` where it has one (ParallelNet's ``history`` branch takes no image), else plane ``i``."""
    if hasattr(model, "branch_inputs"):
        image, state = model.branch_inputs(data)[i]
    else:
        image, state = data["images"][:, i], data["state"]
    cut = slice(None) if b is None else slice(0, b)
    return (None if image is None else image[cut]), state[cut]


def _branch_calls(model: Any, data: dict[str, torch.Tensor], sizes: dict[str, int],
                  amp: Callable[[], Any]) -> dict[tuple[Any, ...], Callable[[], None]]:
    """``(i, size key)``: branch ``i``'s forward + backward on that many samples; ``(i, "fwd")``: its
    forward alone (no graph) on the global batch."""
    calls: dict[tuple[Any, ...], Callable[[], None]] = {}
    for i, branch in enumerate(model.branches):
        for key, b in sizes.items():
            def step(b: int = b, i: int = i, branch: Any = branch) -> None:
                with amp():
                    res = branch(*_branch_input(model, data, i, b))
                torch.autograd.backward(list(res), [torch.ones_like(f) for f in res])
            calls[(i, key)] = step

        def forward(i: int = i, branch: Any = branch) -> None:
            with torch.no_grad(), amp():
                branch(*_branch_input(model, data, i))
        calls[(i, "fwd")] = forward
    return calls


def _fusion_calls(model: Any, loss_fn: Any, data: dict[str, torch.Tensor], sizes: dict[str, int],
                  amp: Callable[[], Any]) -> dict[tuple[Any, ...], Callable[[], None]]:
    """``("fusion", size key)``: the fusion + loss forward + backward on that many samples."""
    with torch.no_grad():
        hyps = [b(*_branch_input(model, data, i)) for i, b in enumerate(model.branches)]

    def step(b: int) -> None:
        leaves = [type(h)(*[f[:b].detach().requires_grad_() for f in h]) for h in hyps]
        with amp():
            fused = model.fuse(leaves)
        loss, _ = loss_fn.fan_in(fused, leaves, data["target"][:b])  # float32 (ModelLoss)
        loss.backward()

    return {("fusion", key): (lambda b=b: step(b)) for key, b in sizes.items()}


def _branch_records(model: Any, data: dict[str, torch.Tensor], sizes: dict[str, int],
                    med: dict[tuple[Any, ...], float]) -> list[dict[str, Any]]:
    from parallel_backbones.wire import Layout

    out = []
    for i, branch in enumerate(model.branches):
        with torch.no_grad():
            width = Layout.of(branch(*_branch_input(model, data, i, 1))).width
        out.append({"fwd_bwd_s": {key: med[(i, key)] for key in sizes}, "fwd_s": med[(i, "fwd")],
                    "params": sum(p.numel() for p in branch.parameters() if p.requires_grad),
                    "width": width})
    return out


def _optimizer_cost(model: Any, cfg: Any, warmup: int, steps: int, dev: torch.device) -> float:
    from launch.training.fit import make_optimizer

    opt = make_optimizer(model.named_parameters(), cfg.optim)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    try:
        return _interleaved({("opt",): opt.step}, warmup, steps, dev)[("opt",)]
    finally:
        model.zero_grad(set_to_none=True)


def measure_costs(cfg: Any, batch: int, warmup: int, steps: int) -> dict[str, Any]:
    """Per-branch and fusion forward + backward times, the optimizer step and the sizes, at 1 thread
    (the CPU) or on the GPU, under the ``[gpu]`` settings the layouts run with (memory format, bf16
    autocast); the RNG is reseeded, the model thrown away. -> a JSON-able dict."""
    from launch.training.build import model_for_data, seed_everything
    from launch.training.gpu import autocast_factory, prepare_model
    from parallel_backbones.engine import ModelLoss

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seed_everything(cfg.train.seed)
        dev = device_of(cfg)
        model = prepare_model(model_for_data(cfg, None).to(dev), cfg.gpu, dev, compiled=False)
        data = {k: v.to(dev) for k, v in synthetic_batch(cfg, batch).items()}
        half, amp = _sizes(batch).get("B/2", 1), autocast_factory(cfg.gpu, dev)
        loss_fn = ModelLoss.of(model, cfg.loss)
        sizes = _sizes(batch)
        calls = {**_branch_calls(model, data, sizes, amp), **_fusion_calls(model, loss_fn, data, sizes, amp)}
        med = _interleaved(calls, warmup, steps, dev)
        return {
            "batch": batch, "half_batch": half, "quarter_batch": sizes.get("B/4", 0), "device": str(dev),
            "autocast": cfg.gpu.autocast, "rounds": {"warmup": warmup, "timed": steps},
            "branches": _branch_records(model, data, sizes, med),
            "fusion": {"fwd_bwd_s": {key: med[("fusion", key)] for key in sizes},
                       "params": sum(p.numel() for p in model.fusion.parameters() if p.requires_grad)},
            "optimizer_s": _optimizer_cost(model, cfg, warmup, steps, dev),
            "param_bytes": 4 * sum(p.numel() for p in model.parameters() if p.requires_grad),
        }
    finally:
        torch.set_num_threads(threads)


def stages_of(costs: dict[str, Any]) -> dict[str, float]:
    """``T_b`` (the mean branch's forward + backward at the global batch) and ``T_f`` (fusion + loss)."""
    tb = statistics.mean(b["fwd_bwd_s"]["B"] for b in costs["branches"])
    return {"T_b": tb, "T_f": costs["fusion"]["fwd_bwd_s"]["B"]}


def mean_costs(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """The mean of two ``measure_costs`` of the same model (before and after the layouts, as the
    capacity: on the 2-core VM one branch's step read 124 ms before the layouts and 99 ms after,
    2026-12-25), with both kept as ``before`` and ``after``: every time averaged, the sizes as they are."""
    def mean(a: Any, b: Any) -> Any:
        if isinstance(a, dict):
            return {k: mean(a[k], b[k]) for k in a}
        if isinstance(a, list):
            return [mean(x, y) for x, y in zip(a, b, strict=True)]
        return (a + b) / 2 if isinstance(a, float) else a

    return {**mean(before, after), "before": before, "after": after}
