"""The measured inputs of the throughput model (``launch.benchmarks.plan``), at one thread on CPU.

    costs = measure_costs(cfg, batch, warmup, steps)
    costs["branches"][i]   # {"fwd_bwd_s": {"B": ..., "B/2": ...}, "fwd_s": ..., "params": ..., "width": ...}
    costs["fusion"]        # the fusion + loss forward + backward at B and B/2, its parameters
    costs["optimizer_s"]   # one optimizer step over every parameter of the model

Each branch is timed on its own plane of the synthetic batch (branches may differ: widths, the
``history`` branch), at the global batch ``B`` and at ``B/2`` so that the model can fit a cost
``a + k b`` a call (a fixed part: launches and Python, what makes small batches slow on a GPU). ``width``
is the floats a sample that one branch's output puts on the wire (``parallel_backbones.wire.Layout``).
"""

from __future__ import annotations

import statistics
from collections.abc import Callable
from typing import Any

import torch

from launch.benchmarks.harness import device_of, synthetic_batch, time_steps


def _median(fn: Callable[[], None], warmup: int, steps: int, dev: torch.device) -> float:
    return statistics.median(time_steps(fn, warmup, steps, 1, dev)[0])


def _branch_costs(model: Any, data: dict[str, torch.Tensor], half: int, warmup: int, steps: int,
                  dev: torch.device, amp: Callable[[], Any]) -> list[dict[str, Any]]:
    from parallel_backbones.wire import Layout

    out = []
    full = data["images"].shape[0]
    for i, branch in enumerate(model.branches):
        def step(b: int, i: int = i, branch: Any = branch) -> None:
            with amp():
                res = branch(data["images"][:b, i], data["state"][:b])
            torch.autograd.backward(list(res), [torch.ones_like(f) for f in res])

        def forward(i: int = i, branch: Any = branch) -> None:
            with torch.no_grad(), amp():
                branch(data["images"][:, i], data["state"])

        with torch.no_grad():
            width = Layout.of(branch(data["images"][:1, i], data["state"][:1])).width
        out.append({
            "fwd_bwd_s": {"B": _median(lambda: step(full), warmup, steps, dev),
                          "B/2": _median(lambda: step(half), warmup, steps, dev)},
            "fwd_s": _median(forward, warmup, steps, dev),
            "params": sum(p.numel() for p in branch.parameters() if p.requires_grad),
            "width": width,
        })
    return out


def _fusion_costs(model: Any, loss_fn: Any, data: dict[str, torch.Tensor], half: int, warmup: int,
                  steps: int, dev: torch.device, amp: Callable[[], Any]) -> dict[str, Any]:
    with torch.no_grad():
        hyps = [b(data["images"][:, i], data["state"]) for i, b in enumerate(model.branches)]

    def step(b: int) -> None:
        leaves = [type(h)(*[f[:b].detach().requires_grad_() for f in h]) for h in hyps]
        with amp():
            fused = model.fuse(leaves)
        loss, _ = loss_fn.fan_in(fused, leaves, data["target"][:b])  # float32 (ModelLoss)
        loss.backward()

    full = data["images"].shape[0]
    return {"fwd_bwd_s": {"B": _median(lambda: step(full), warmup, steps, dev),
                          "B/2": _median(lambda: step(half), warmup, steps, dev)},
            "params": sum(p.numel() for p in model.fusion.parameters() if p.requires_grad)}


def _optimizer_cost(model: Any, cfg: Any, warmup: int, steps: int, dev: torch.device) -> float:
    from launch.training.fit import make_optimizer

    opt = make_optimizer(model.named_parameters(), cfg.optim)
    for p in model.parameters():
        p.grad = torch.zeros_like(p)
    try:
        return _median(opt.step, warmup, steps, dev)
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
        half, amp = max(1, batch // 2), autocast_factory(cfg.gpu, dev)
        loss_fn = ModelLoss.of(model, cfg.loss)
        return {
            "batch": batch, "half_batch": half, "device": str(dev), "autocast": cfg.gpu.autocast,
            "branches": _branch_costs(model, data, half, warmup, steps, dev, amp),
            "fusion": _fusion_costs(model, loss_fn, data, half, warmup, steps, dev, amp),
            "optimizer_s": _optimizer_cost(model, cfg, warmup, steps, dev),
            "param_bytes": 4 * sum(p.numel() for p in model.parameters() if p.requires_grad),
        }
    finally:
        torch.set_num_threads(threads)


def stages_of(costs: dict[str, Any]) -> dict[str, float]:
    """``T_b`` (the mean branch's forward + backward at the global batch) and ``T_f`` (fusion + loss)."""
    tb = statistics.mean(b["fwd_bwd_s"]["B"] for b in costs["branches"])
    return {"T_b": tb, "T_f": costs["fusion"]["fwd_bwd_s"]["B"]}
