"""What the machine allows: ``W`` independent single-thread processes doing the same branch work at once.

    cap = machine_capacity(cfg, batch, worlds=[1, 2], warmup=2, steps=6)
    cap[2]["capacity"]      # W * t(1) / t(W): 2.0 on two free cores, less where vCPUs share a core

Each process (one thread) times one branch's forward + backward on the global batch (the work of a
branch rank) with no communication; the processes start their timed steps together (one barrier) and
``t(W)`` is the median over processes of their median step. On a VM two vCPUs may be hyper-threads of
one core, or the host may be busy: ``capacity`` is the speed-up any layout of ``W`` single-thread ranks
could reach at most on this machine now, which the train benchmark reports each layout against.

For ``W > 1`` the same processes then time a gloo all-reduce over all of them (one float32 tensor) of the
model's gradient bytes and of an eighth of them, two ways (``cap[W]["allreduce"]``): ``idle``, each
call after a barrier, the transport alone; ``after_compute``, the branch step followed by the all-reduce
less the step alone, the sync as DDP meets it (the slower rank's wait, the cores just busy): on the
2-core VM 10 MB took 6.6 ms idle and 40-55 ms after compute (2026-12-25). ``bench plan`` turns each pair
into a link latency and bandwidth (``plan.link_of``): ``idle`` for messages, ``after_compute`` for the
gradient sync of a CPU step, instead of a named loopback figure.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path
from typing import Any

import torch

from launch.benchmarks.harness import device_of, synthetic_batch, time_steps
from launch.training.gpu import StepTimer


def _branch_step(cfg: Any, batch: int) -> tuple[Any, int, torch.device]:
    """One branch's forward + backward on ``batch`` samples at 1 thread (a callable), the bytes of the
    whole model's trainable parameters (the gradients a DDP step all-reduces) and the device."""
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

    return step, 4 * sum(p.numel() for p in model.parameters() if p.requires_grad), dev


def allreduce_sizes(param_bytes: int) -> list[int]:
    """The message sizes the all-reduce is timed at: the model's gradients and an eighth of them (two
    sizes give the link's latency and bandwidth, ``plan.link_of``)."""
    return [param_bytes, max(4, param_bytes // 8)]


def _allreduce_work(step: Any, base_s: float, nbytes: list[int], warmup: int,
                    steps: int) -> dict[str, list[float]]:
    """Seconds of a gloo all-reduce of each of ``nbytes`` (float32) over every rank, two ways:
    ``idle_s``, each call after a barrier with nothing else running (the transport); ``after_compute_s``,
    the median step of ``step`` followed by the all-reduce, less ``base_s`` (the step alone): what a
    gradient sync costs right after the backward, as DDP's comes, with the wait for the slower rank and
    the cores just busy computing."""
    import torch.distributed as dist

    timer, idle, busy = StepTimer(torch.device("cpu")), [], []
    for n in nbytes:
        t = torch.ones(max(1, n // 4))
        for _ in range(warmup):
            dist.all_reduce(t)
        per = []
        for _ in range(steps):
            dist.barrier()
            per.append(timer.time(lambda t=t: dist.all_reduce(t)))
        idle.append(statistics.median(per))
        both = time_steps(lambda t=t: (step(), dist.all_reduce(t)), warmup, steps, 1, torch.device("cpu"),
                          dist.barrier)[0]
        busy.append(max(statistics.median(both) - base_s, 0.0))
    return {"idle_s": idle, "after_compute_s": busy}


def _capacity_rank(cfg: Any, batch: int, warmup: int, steps: int, result: str) -> None:
    import torch.distributed as dist

    from parallel_backbones.distributed import init_distributed, shutdown_distributed

    init_distributed(cfg.dist.timeout_s, device="cpu", cores=_world_size(), backend="gloo")
    try:
        step, param_bytes, dev = _branch_step(cfg, batch)
        times = time_steps(step, warmup, steps, 1, dev, dist.barrier)[0]
        sizes = allreduce_sizes(param_bytes)
        reduce = (_allreduce_work(step, statistics.median(times), sizes, warmup, steps)
                  if dist.get_world_size() > 1 else {})
        parts: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(parts, {"times": times, "bytes": sizes, **reduce})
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
    """``{W: {"step_ms", "per_process_ms", "capacity", "allreduce"}}`` for each ``W`` (``W = 1`` is always
    run: the reference); ``capacity = W * t(1) / t(W)``; ``allreduce`` (``W > 1``): ``{"bytes": [..],
    "idle": [ms..], "after_compute": [ms..]}``, the median over ranks of each rank's all-reduce time of
    each size (``_allreduce_work``)."""
    from parallel_backbones.distributed import launch

    out: dict[int, dict[str, Any]] = {}
    for w in sorted({1, *worlds}):
        with tempfile.TemporaryDirectory(prefix="parallelnet-capacity-") as tmp:
            path = str(Path(tmp) / "times.json")
            launch(_capacity_rank, w, (cfg, batch, warmup, steps, path), cores=w)
            parts = json.loads(Path(path).read_text())
        per = [statistics.median(p["times"]) for p in parts]
        out[w] = {"step_ms": 1000 * statistics.median(per), "per_process_ms": [1000 * t for t in per]}
        if w > 1:
            sizes = parts[0]["bytes"]
            out[w]["allreduce"] = {"bytes": sizes, **{
                key: [1000 * statistics.median(p[f"{key}_s"][i] for p in parts) for i in range(len(sizes))]
                for key in ("idle", "after_compute")}}
    t1 = out[1]["step_ms"]
    for w, rec in out.items():
        rec["capacity"] = w * t1 / rec["step_ms"]
    return out
