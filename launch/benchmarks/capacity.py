"""What the machine allows: ``W`` independent single-thread processes doing the same branch work at once.

    rec = capacity_record(t1, per_rank)   # the rounds' step times alone and of each of W ranks at once
    rec["capacity"]                       # W * t(1) / t(W): 2.0 on two free cores, less where vCPUs share

Each process (one thread) times one branch's forward + backward on the global batch (the work of a
branch rank, ``branch_step``) with no communication; the ``W`` processes start their timed steps
together (one barrier) and ``t(W)`` is the median over processes of their median step; ``t(1)`` is one
process alone. ``launch.benchmarks.rounds`` times both in every round, between the layouts' steps, so
that ``t(1)``, ``t(W)`` and the layouts see the same machine. On a VM two vCPUs may be hyper-threads of
one core, or the host may be busy: ``capacity`` is the speed-up any layout of ``W`` single-thread ranks
could reach at most on this machine now, which the train benchmark reports each layout against.

For ``W > 1`` the same processes then time a gloo all-reduce over all of them (one float32 tensor) of the
model's gradient bytes and of an eighth of them, two ways (``allreduce_work``): ``idle``, each
call after a barrier, the transport alone; ``after_compute``, the branch step followed by the all-reduce
less the step alone, the sync as DDP meets it (the slower rank's wait, the cores just busy): on the
2-core VM 10 MB took 6.6 ms idle and 40-55 ms after compute (2026-12-25). ``bench plan`` turns each pair
into a link latency and bandwidth (``plan.link_of``): ``idle`` for messages, ``after_compute`` for the
gradient sync of a CPU step, instead of a named loopback figure.
"""

from __future__ import annotations

import statistics
from typing import Any

import torch

from launch.benchmarks.harness import device_of, synthetic_batch, time_steps
from launch.training.gpu import StepTimer


def branch_step(cfg: Any, batch: int) -> tuple[Any, int, torch.device]:
    """One branch's forward + backward on ``batch`` samples (a callable; the caller sets the thread count:
    1), the bytes of the whole model's trainable parameters (the gradients a DDP step all-reduces) and the
    device."""
    from launch.training.build import model_for_data, seed_everything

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


def allreduce_work(step: Any, base_s: float, nbytes: list[int], warmup: int,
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


def capacity_record(t1: list[float], per_rank: list[list[float]]) -> dict[str, Any]:
    """The capacity of ``W = len(per_rank)`` from the rounds: ``t1[r]``, round ``r``'s median step of one
    process alone; ``per_rank[k][r]``, rank ``k``'s of round ``r`` with all ``W`` running at once. A
    round's capacity is ``W t1[r] / t(W)[r]`` (``t(W)``: the median over the ranks), the record's the
    median over rounds. -> ``{"capacity", "rounds", "step_ms", "per_process_ms"}`` (ms: medians over
    rounds).

    :raises ValueError: rounds missing on a rank."""
    w, n = len(per_rank), len(t1)
    if n == 0 or any(len(p) != n for p in per_rank):
        raise ValueError(f"capacity_record: {n} rounds alone but {[len(p) for p in per_rank]} on the ranks")
    tw = [statistics.median(p[r] for p in per_rank) for r in range(n)]
    rounds = [w * a / b for a, b in zip(t1, tw, strict=True)]
    return {"capacity": statistics.median(rounds), "rounds": rounds,
            "step_ms": 1000 * statistics.median(tw),
            "per_process_ms": [1000 * statistics.median(p) for p in per_rank]}


def allreduce_record(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """``{"bytes": [..], "idle": [ms..], "after_compute": [ms..]}``: the median over the ranks' ``parts``
    (each ``{"bytes", "idle_s", "after_compute_s"}`` of ``allreduce_work`` + its sizes) of each size."""
    sizes = parts[0]["bytes"]
    return {"bytes": sizes, **{
        key: [1000 * statistics.median(p[f"{key}_s"][i] for p in parts) for i in range(len(sizes))]
        for key in ("idle", "after_compute")}}
