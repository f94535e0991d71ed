"""What the fan-in puts on the wire: branch outputs packed into one tensor, and the point-to-point
messages that carry it.

    layout = Layout.of(branch(img[:1], state[:1]))           # learned once, from one sample
    packed = pack(stage_outputs)                             # [B, n_local * layout.width] float32
    hyps = unpack(packed, layout, n_local)                   # differentiable views, one per branch
    link = Link(device, staged=False)                        # NCCL, or gloo on CPU
    pending = link.isend(packed.detach(), dst=0); ...; pending.wait()
    incoming = link.irecv(shape, src=1); tensor = incoming.wait()   # on ``device``

Every message is contiguous float32 with the same shape on both sides (``tests/message_contract.py``
checks it on every message of the runner's tests). ``staged=True`` is the mode for several ranks on one
GPU: NCCL refuses two ranks on a device and gloo cannot send CUDA tensors, so with the gloo backend and a
CUDA device each message goes through a pinned CPU buffer (device -> host copy, a wait for it, the
send; the receive into a pinned buffer, then host -> device). On CPU, or with NCCL, tensors are sent as
they are.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor


@dataclass(frozen=True)
class Layout:
    """Trailing shapes of one branch's output fields and the output type (a NamedTuple class)."""

    out_type: type
    field_shapes: tuple[tuple[int, ...], ...]

    @classmethod
    def of(cls, output: Any) -> Layout:
        """The layout of one branch output (a NamedTuple of ``[B, ...]`` tensors)."""
        return cls(type(output), tuple(tuple(f.shape[1:]) for f in output))

    @property
    def width(self) -> int:
        """Floats one branch's output takes in a packed row."""
        return sum(math.prod(shape) for shape in self.field_shapes)


def pack(outputs: Sequence[Any]) -> Tensor:
    """Branch outputs (NamedTuples of ``[B, ...]`` tensors) -> one ``[B, sum of widths]`` float32 tensor
    (differentiable; any autocast dtype is widened to float32)."""
    pieces = [f.reshape(f.shape[0], -1).float() for out in outputs for f in out]
    return torch.cat(pieces, dim=1)


def unpack(packed: Tensor, layout: Layout, n: int) -> list[Any]:
    """Inverse of :func:`pack` for ``n`` branches: ``[B, n * layout.width]`` -> ``n`` outputs of
    ``layout.out_type`` (differentiable views)."""
    b = packed.shape[0]
    sizes = [math.prod(s) for s in layout.field_shapes]
    chunks = packed.split(sizes * n, dim=1)
    outs = []
    for k in range(n):
        fields = chunks[k * len(sizes) : (k + 1) * len(sizes)]
        outs.append(
            layout.out_type(*[c.reshape(b, *s) for c, s in zip(fields, layout.field_shapes, strict=True)])
        )
    return outs


class Pending:
    """A message in flight; :meth:`wait` returns the received tensor on the link's device (a send
    returns the tensor it sent). Keeps every buffer alive until then."""

    def __init__(self, work: Any, buffer: Tensor, result: Tensor | None = None,
                 device: torch.device | None = None) -> None:
        self.work, self.buffer, self.result, self.device = work, buffer, result, device

    def wait(self) -> Tensor:
        self.work.wait()
        if self.result is None:  # a staged receive: host -> device once it has arrived
            self.result = self.buffer.to(self.device, non_blocking=True)
        return self.result


class Link:
    """Point-to-point messages of one rank on ``device`` (``staged``: through pinned CPU buffers, the
    gloo-with-CUDA mode)."""

    def __init__(self, device: torch.device, staged: bool = False) -> None:
        if staged and device.type != "cuda":
            raise ValueError("staged messages are for a CUDA device under gloo; on CPU send directly")
        self.device = device
        self.staged = staged
        self.reduce_device = torch.device("cpu") if staged else device  # where collectives' tensors live

    def _host(self, like: Tensor) -> Tensor:
        return torch.empty(like.shape, dtype=like.dtype, pin_memory=True)

    def isend(self, tensor: Tensor, dst: int) -> Pending:
        """Send a contiguous ``tensor`` (not touched again until the returned message is waited on)."""
        if not self.staged:
            return Pending(dist.isend(tensor, dst=dst), tensor, tensor)
        host = self._host(tensor)
        host.copy_(tensor, non_blocking=True)
        torch.cuda.current_stream(self.device).synchronize()  # the copy is done before gloo reads it
        return Pending(dist.isend(host, dst=dst), host, tensor)

    def irecv(self, shape: Sequence[int], src: int, dtype: torch.dtype = torch.float32) -> Pending:
        """Receive a ``shape`` tensor from ``src``; :meth:`Pending.wait` gives it on the device."""
        if not self.staged:
            buf = torch.empty(tuple(shape), dtype=dtype, device=self.device)
            return Pending(dist.irecv(buf, src=src), buf, buf)
        host = torch.empty(tuple(shape), dtype=dtype, pin_memory=True)
        return Pending(dist.irecv(host, src=src), host, None, self.device)

    def recv(self, shape: Sequence[int], src: int, dtype: torch.dtype = torch.float32) -> Tensor:
        """Blocking :meth:`irecv`."""
        return self.irecv(shape, src, dtype).wait()

    def all_reduce(self, tensor: Tensor, group: Any = None) -> Tensor:
        """Sum ``tensor`` over ``group`` (default: the world); -> the sum on ``tensor``'s device."""
        t = tensor.to(self.reduce_device)
        dist.all_reduce(t, group=group)
        return t.to(tensor.device, non_blocking=True) if t.device != tensor.device else t


__all__ = ["Layout", "Link", "Pending", "pack", "unpack"]
