"""The measured inputs of the throughput model (``launch.benchmarks.plan``), at one thread on CPU.

    costs = measure_costs(cfg, batch, warmup, steps)
    costs["branches"][i]   # {"fwd_bwd_s": {"B": .., "B/2": .., "B/4": ..}, "fwd_s", "params", "width"}
    costs["fusion"]        # the fusion + loss forward + backward at B, B/2 and B/4, its parameters
    costs["optimizer_s"]   # one optimizer step over every parameter of the model

Each branch is timed on its own plane of the synthetic batch (branches may differ: widths, the
``history`` branch), at the global batch ``B``, at ``B/2`` and at ``B/4`` (the micro-batches of m = 1, 2,
4) so that the model can fit a cost ``a + k b`` a call through all three (a fixed part: launches and
Python, what makes small batches slow). Every call (each branch at each size, its forward alone, the
fusion at each size, the optimizer step) is timed in passes, one call each a pass, after ``warmup``
untimed passes of all of them, and each keeps the median of its timed passes (``CostCalls``): the
machine's drift lands on every call alike instead of on whichever is timed first. ``bench train`` runs
the passes inside its rounds, between the layouts' steps (``launch.benchmarks.rounds``). ``width`` is
the floats a sample that one branch's output puts on the wire (``parallel_backbones.wire.Layout``).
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


class CostCalls:
    """Every call ``measure_costs`` times, built once (a fresh model, the RNG reseeded); ``timed_pass``
    times each call once, ``record`` gives the medians so far. The caller sets the thread count (1 on
    CPU): ``launch.benchmarks.rounds`` interleaves the passes with the layouts' steps."""

    def __init__(self, cfg: Any, batch: int) -> None:
        from launch.training.build import model_for_data, seed_everything
        from launch.training.fit import make_optimizer
        from launch.training.gpu import autocast_factory, prepare_model
        from parallel_backbones.engine import ModelLoss

        seed_everything(cfg.train.seed)
        self.cfg, self.batch, self.dev = cfg, batch, device_of(cfg)
        self.model = prepare_model(model_for_data(cfg, None).to(self.dev), cfg.gpu, self.dev, compiled=False)
        self.data = {k: v.to(self.dev) for k, v in synthetic_batch(cfg, batch).items()}
        self.sizes, amp = _sizes(batch), autocast_factory(cfg.gpu, self.dev)
        loss_fn = ModelLoss.of(self.model, cfg.loss)
        for p in self.model.parameters():  # every parameter has a gradient: the optimizer steps them all
            p.grad = torch.zeros_like(p)
        opt = make_optimizer(self.model.named_parameters(), cfg.optim)
        self.calls = {**_branch_calls(self.model, self.data, self.sizes, amp),
                      **_fusion_calls(self.model, loss_fn, self.data, self.sizes, amp), ("opt",): opt.step}
        self.timer = StepTimer(self.dev)
        self.times: dict[tuple[Any, ...], list[float]] = {key: [] for key in self.calls}

    def untimed_pass(self) -> None:
        for fn in self.calls.values():
            fn()

    def timed_pass(self) -> None:
        for key, fn in self.calls.items():
            self.times[key].append(self.timer.time(fn))

    def record(self) -> dict[str, Any]:
        """-> the ``measure_costs`` dict: each call's median over the timed passes.

        :raises ValueError: no pass was timed."""
        if not self.times[("opt",)]:
            raise ValueError("CostCalls.record: no timed pass yet (call timed_pass first)")
        med = {key: statistics.median(t) for key, t in self.times.items()}
        sizes, model = self.sizes, self.model
        return {
            "batch": self.batch, "half_batch": sizes.get("B/2", 1), "quarter_batch": sizes.get("B/4", 0),
            "device": str(self.dev), "autocast": self.cfg.gpu.autocast,
            "rounds": {"timed": len(self.times[("opt",)])},
            "branches": _branch_records(model, self.data, sizes, med),
            "fusion": {"fwd_bwd_s": {key: med[("fusion", key)] for key in sizes},
                       "params": sum(p.numel() for p in model.fusion.parameters() if p.requires_grad)},
            "optimizer_s": med[("opt",)],
            "param_bytes": 4 * sum(p.numel() for p in model.parameters() if p.requires_grad),
        }


def measure_costs(cfg: Any, batch: int, warmup: int, steps: int) -> dict[str, Any]:
    """Per-branch and fusion forward + backward times, the optimizer step and the sizes, at 1 thread
    (the CPU) or on the GPU, under the ``[gpu]`` settings the layouts run with (memory format, bf16
    autocast), in ``steps`` passes after ``warmup`` (``CostCalls``); the model thrown away. -> a JSON-able
    dict."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        calls = CostCalls(cfg, batch)
        for _ in range(warmup):
            calls.untimed_pass()
        for _ in range(max(1, steps)):
            calls.timed_pass()
        return calls.record()
    finally:
        torch.set_num_threads(threads)


def stages_of(costs: dict[str, Any]) -> dict[str, float]:
    """``T_b`` (the mean branch's forward + backward at the global batch) and ``T_f`` (fusion + loss)."""
    tb = statistics.mean(b["fwd_bwd_s"]["B"] for b in costs["branches"])
    return {"T_b": tb, "T_f": costs["fusion"]["fwd_bwd_s"]["B"]}
