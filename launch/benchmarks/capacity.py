"""What the machine allows: ``W`` independent single-thread processes doing the same branch work at once.

    cap = machine_capacity(cfg, batch, worlds=[1, 2], warmup=2, steps=6)
    cap[2]["capacity"]      # W * t(1) / t(W): 2.0 on two free cores, less where vCPUs share a core

Each process (one thread) times one branch's forward + backward on the global batch (the work of a
branch rank) with no communication; the processes start their timed steps together (one barrier) and
``t(W)`` is the median over processes of their median step. On a VM two vCPUs may be hyper-threads of
one core, or the host may be busy: ``capacity`` is the speed-up any layout of ``W`` single-thread ranks
could reach at most on this machine now, which the train benchmark reports each layout against.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

import torch

from launch.benchmarks.harness import device_of, synthetic_batch, time_steps


def _branch_work(cfg: Any, batch: int, warmup: int, steps: int) -> list[float]:
    """Step times (s) of one branch's forward + backward on ``batch`` samples, at 1 thread."""
    from launch.training.build import model_for_data, seed_everything

    torch.set_num_threads(1)
    seed_everything(cfg.train.seed)
    dev = device_of(cfg)
    model = model_for_data(cfg, None).to(dev)
    branch = model.branches[0] if hasattr(model, "branches") else model
    data = {k: v.to(dev) for k, v in synthetic_batch(cfg, batch).items()}

    def step() -> None:
        out = branch(data["images"][:, 0], data["state"])
        tensors = [out] if isinstance(out, torch.Tensor) else list(out)
        torch.autograd.backward(tensors, [torch.ones_like(t) for t in tensors])

    import torch.distributed as dist

    return time_steps(step, warmup, steps, 1, dev, dist.barrier)[0]


def _capacity_rank(cfg: Any, batch: int, warmup: int, steps: int, result: str) -> None:
    import torch.distributed as dist

    from parallel_backbones.distributed import init_distributed, shutdown_distributed

    init_distributed(cfg.dist.timeout_s, device="cpu", cores=_world_size(), backend="gloo")
    try:
        times = _branch_work(cfg, batch, warmup, steps)
        parts: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(parts, times)
        if dist.get_rank() == 0:
            Path(result).write_text(json.dumps(parts))
    finally:
        shutdown_distributed()


def _world_size() -> int:
    """The cores the capacity ranks share: one each (``WORLD_SIZE`` of the launched job)."""
    import os

    return int(os.environ.get("WORLD_SIZE", "1"))


def machine_capacity(cfg: Any, batch: int, worlds: list[int], warmup: int,
                     steps: int) -> dict[int, dict[str, Any]]:
    """``{W: {"step_ms", "per_process_ms", "capacity"}}`` for each ``W`` (``W = 1`` is always run: the
    reference); ``capacity = W * t(1) / t(W)``."""
    from parallel_backbones.distributed import launch

    out: dict[int, dict[str, Any]] = {}
    for w in sorted({1, *worlds}):
        with tempfile.TemporaryDirectory(prefix="parallelnet-capacity-") as tmp:
            path = str(Path(tmp) / "times.json")
            launch(_capacity_rank, w, (cfg, batch, warmup, steps, path), cores=w)
            per = [statistics.median(t) for t in json.loads(Path(path).read_text())]
        out[w] = {"step_ms": 1000 * statistics.median(per), "per_process_ms": [1000 * t for t in per]}
    t1 = out[1]["step_ms"]
    for w, rec in out.items():
        rec["capacity"] = w * t1 / rec["step_ms"]
    return out
