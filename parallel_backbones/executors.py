"""Ways to run N same-architecture branches on one device (no torch.distributed here).

    hyps = run_branches(model.branches, images, state, "batched")   # images [B, N, 3, H, W], state [B, 3]
    # -> list of N BranchOutput(trajectories [B, K_b, 12, 2], logits [B, K_b], feature [B, D])

Executors (``ParallelNet.branch_executor``, set from the run config's ``gpu.branch_executor``):

- ``sequential``: branch after branch (the reference semantics).
- ``streams``: one CUDA stream a branch (each side stream waits for the current one, and the current one
  for all of them before the outputs are used); ``sequential`` off CUDA.
- ``batched``: the branches' parameters and buffers stacked ([N, ...]) and one branch module run with
  ``torch.func.functional_call`` under ``torch.vmap`` over the stack (N grouped kernels instead of N). In
  training mode BatchNorm's running statistics are updated per branch, exactly as ``sequential``; it
  raises ``ExecutorError`` under autocast and for branches of different architectures.

``auto`` is ``sequential`` on every device (``DEFAULT_EXECUTOR``). Why each works as it does, and what was
measured: ``docs/runner.md`` ("Executors in one process").
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from parallel_backbones.branch import BranchOutput

EXECUTORS = ("auto", "sequential", "streams", "batched")
DEFAULT_EXECUTOR = {"cpu": "sequential", "cuda": "sequential"}

__all__ = ["BATCHED_AUTOCAST", "EXECUTORS", "DEFAULT_EXECUTOR", "ExecutorError", "resolve_executor",
           "run_branches", "run_sequential", "run_streams", "run_batched", "check_same_architecture"]


BATCHED_AUTOCAST = (
    "gpu.branch_executor='batched' does not run under autocast (torch.vmap keeps parts of the branches in "
    "float32, pytorch#192617); use gpu.branch_executor=sequential or streams with gpu.autocast=bf16"
)


class ExecutorError(ValueError):
    """An executor that cannot run these branches (unknown name, different architectures)."""


def resolve_executor(name: str, device: torch.device | str) -> str:
    """The executor that ``name`` means on ``device``: ``auto`` -> the device's default, ``streams`` ->
    ``sequential`` off CUDA. Raises ``ExecutorError`` for an unknown name."""
    if name not in EXECUTORS:
        raise ExecutorError(f"gpu.branch_executor={name!r} is not valid; choose one of {list(EXECUTORS)}")
    kind = torch.device(device).type
    if name == "auto":
        return DEFAULT_EXECUTOR.get(kind, "sequential")
    if name == "streams" and kind != "cuda":
        return "sequential"
    return name


def _split_images(images: torch.Tensor, n: int) -> list[torch.Tensor]:
    if images.ndim != 5 or images.shape[1] != n:
        raise ValueError(f"images must be [B, {n}, 3, H, W] for {n} branches, got {tuple(images.shape)}")
    return [images[:, i] for i in range(n)]


def run_sequential(branches: Sequence[nn.Module], images: torch.Tensor, state: torch.Tensor
                   ) -> list[BranchOutput]:
    """Branch ``i`` on ``images[:, i]``, one after another. images [B, N, 3, H, W], state [B, 3]."""
    return [b(x, state) for b, x in zip(branches, _split_images(images, len(branches)), strict=True)]


_STREAMS: dict[tuple[int, int], list[torch.cuda.Stream]] = {}


def _side_streams(device: torch.device, n: int) -> list[torch.cuda.Stream]:
    key = (device.index if device.index is not None else torch.cuda.current_device(), n)
    if key not in _STREAMS:
        _STREAMS[key] = [torch.cuda.Stream(device=device) for _ in range(n)]
    return _STREAMS[key]


def run_streams(branches: Sequence[nn.Module], images: torch.Tensor, state: torch.Tensor
                ) -> list[BranchOutput]:
    """Each branch on its own CUDA stream (``sequential`` when ``images`` is not on CUDA)."""
    if images.device.type != "cuda":
        return run_sequential(branches, images, state)
    xs = _split_images(images, len(branches))
    current = torch.cuda.current_stream(images.device)
    streams = _side_streams(images.device, len(branches))
    outs: list[BranchOutput] = []
    for b, x, s in zip(branches, xs, streams, strict=True):
        s.wait_stream(current)
        with torch.cuda.stream(s):
            outs.append(b(x, state))
    for s in streams:
        current.wait_stream(s)
    for out in outs:  # the caching allocator must not reuse these blocks for the side streams too early
        for t in out:
            t.record_stream(current)
    return outs


def check_same_architecture(branches: Sequence[nn.Module]) -> None:
    """Raise ``ExecutorError`` unless every branch has the same type, parameter/buffer names and shapes
    and the same head settings (what ``batched`` needs)."""
    first = branches[0]

    def signature(m: nn.Module) -> tuple:
        return (type(m), tuple((n, tuple(p.shape), p.dtype) for n, p in m.named_parameters()),
                tuple((n, tuple(p.shape), p.dtype) for n, p in m.named_buffers()),
                getattr(m, "num_modes", None), getattr(m, "horizon", None), getattr(m, "traj_scale", None))

    ref = signature(first)
    for i, b in enumerate(branches[1:], 1):
        if signature(b) != ref:
            raise ExecutorError(f"branch_executor='batched' needs branches of one architecture; branch {i} "
                                "differs from branch 0 (types, parameter shapes or head settings); use "
                                "gpu.branch_executor=sequential")
    if any(m.training != first.training for b in branches for m in b.modules()):
        raise ExecutorError("branch_executor='batched' needs all branches in the same train/eval mode")


def run_batched(branches: Sequence[nn.Module], images: torch.Tensor, state: torch.Tensor
                ) -> list[BranchOutput]:
    """All branches as one vmapped ``functional_call`` over their stacked parameters and buffers.

    images [B, N, 3, H, W], state [B, 3] -> N ``BranchOutput``. Same results as ``run_sequential`` (to
    rounding), gradients reach every branch's own parameters, and in training mode every branch's BatchNorm
    running statistics are updated as ``sequential`` would."""
    n = len(branches)
    _split_images(images, n)
    if n == 1:
        return run_sequential(branches, images, state)
    if torch.is_autocast_enabled(images.device.type):
        raise ExecutorError(BATCHED_AUTOCAST)
    check_same_architecture(branches)
    named = [dict(b.named_parameters()) for b in branches]
    params = {k: torch.stack([p[k] for p in named]) for k in named[0]}
    buf_named = [dict(b.named_buffers()) for b in branches]
    buffers = {k: torch.stack([bf[k] for bf in buf_named]) for k in buf_named[0]}
    base = branches[0]

    def one(p: dict[str, torch.Tensor], bf: dict[str, torch.Tensor], x: torch.Tensor) -> tuple:
        return tuple(torch.func.functional_call(base, (p, bf), (x, state)))

    stacked = torch.vmap(one, in_dims=(0, 0, 1))(params, buffers, images)
    if base.training and buffers:  # the running statistics were updated in the stacked copies
        with torch.no_grad():
            for k, v in buffers.items():
                for i, bf in enumerate(buf_named):
                    bf[k].copy_(v[i])
    return [BranchOutput(*(t[i] for t in stacked)) for i in range(n)]


def run_branches(branches: Sequence[nn.Module], images: torch.Tensor, state: torch.Tensor,
                 executor: str = "auto") -> list[BranchOutput]:
    """Run branch ``i`` on ``images[:, i]`` with ``executor`` (resolved for the images' device).

    images [B, N, 3, H, W] uint8|float, state [B, 3] -> N ``BranchOutput``."""
    name = resolve_executor(executor, images.device)
    if name == "batched":
        return run_batched(branches, images, state)
    if name == "streams":
        return run_streams(branches, images, state)
    return run_sequential(branches, images, state)
