"""What the fan-in puts on the wire: branch outputs packed into one tensor, and the point-to-point
messages that carry it.

    layout = Layout.of(output, rows=b, branch=i)              # learned once per branch, from a probe
    packed = pack(stage_outputs, layouts)                     # [B, sum of widths], the layouts' wire dtype
    outs = unpack(packed, layouts)                            # differentiable views, one per branch
    link = Link(device, staged=False)                         # NCCL, or gloo on CPU
    pending = link.isend(packed.detach(), dst=0); ...; pending.wait()
    incoming = link.irecv(shape, src=1); tensor = incoming.wait()   # on ``device``

A branch output is a floating tensor ``[B, ...]``, a tuple or NamedTuple of them, or a dict of them (nested
structures too); :func:`unpack` gives it back in the same structure. Every message is contiguous, float32
(float64 when a field of that message is float64: autocast's bf16/fp16 fields are widened to float32) and
has the same shape on both sides (``tests/message_contract.py``). ``staged=True`` is the mode for several
ranks on one GPU: with the gloo backend and a CUDA device each message goes through a pinned CPU buffer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor


class OutputError(ValueError):
    """A branch output the fan-in cannot carry (not floating tensors with the batch first)."""


def _is_namedtuple(x: Any) -> bool:
    return isinstance(x, tuple) and hasattr(type(x), "_fields")


@dataclass(frozen=True)
class Layout:
    """The structure of one branch's output: ``kind`` ``tensor`` (``shape`` trailing dims, ``dtype``),
    ``tuple``/``namedtuple`` (``out_type``, ``children``) or ``dict`` (``keys``, ``children``)."""

    kind: str
    shape: tuple[int, ...] = ()
    dtype: torch.dtype = torch.float32
    out_type: type | None = None
    keys: tuple[Any, ...] = ()
    children: tuple[Layout, ...] = ()

    @classmethod
    def of(cls, output: Any, rows: int | None = None, branch: int | str = "?") -> Layout:
        """The layout of a branch output whose batch dimension is ``rows`` (checked when given).

        :raises OutputError: a field that is not a floating tensor with the batch first."""
        if isinstance(output, Tensor):
            where = f"branch {branch}"
            if not output.is_floating_point():
                raise OutputError(f"{where} returned a {output.dtype} tensor; the fan-in carries floating "
                                  "tensors only (with gradients): return integers as floats or compute them "
                                  "in fuse")
            if output.ndim == 0 or (rows is not None and output.shape[0] != rows):
                raise OutputError(f"{where} returned shape {tuple(output.shape)} for a batch of {rows}: "
                                  "every output tensor must have the batch dimension first")
            return cls("tensor", tuple(output.shape[1:]), output.dtype)
        if isinstance(output, Mapping):
            keys = tuple(output)
            return cls("dict", keys=keys, children=tuple(cls.of(output[k], rows, branch) for k in keys))
        if isinstance(output, tuple | list):
            kind = "namedtuple" if _is_namedtuple(output) else "tuple"
            return cls(kind, out_type=type(output), children=tuple(cls.of(x, rows, branch) for x in output))
        raise OutputError(f"branch {branch} returned a {type(output).__name__}; return a tensor, a tuple / "
                          "NamedTuple or a dict of floating tensors with the batch first")

    def leaves(self) -> list[Layout]:
        """The tensor fields in packing order."""
        if self.kind == "tensor":
            return [self]
        return [leaf for child in self.children for leaf in child.leaves()]

    @property
    def width(self) -> int:
        """Numbers one sample of this output takes in a packed row."""
        return sum(math.prod(leaf.shape) for leaf in self.leaves())


def wire_dtype(layouts: Sequence[Layout]) -> torch.dtype:
    """float64 when any field of ``layouts`` is float64, else float32."""
    return torch.float64 if any(f.dtype == torch.float64 for lay in layouts for f in lay.leaves()) \
        else torch.float32


def _flatten(output: Any) -> list[Tensor]:
    if isinstance(output, Tensor):
        return [output]
    values = output.values() if isinstance(output, Mapping) else output
    return [t for v in values for t in _flatten(v)]


def pack(outputs: Sequence[Any], layouts: Sequence[Layout]) -> Tensor:
    """Branch outputs -> one ``[B, sum of widths]`` tensor of ``wire_dtype(layouts)`` (differentiable).

    :raises OutputError: a field whose batch dimension differs from the first field's."""
    dtype = wire_dtype(layouts)
    pieces = [t for out in outputs for t in _flatten(out)]
    b = pieces[0].shape[0]
    for t in pieces:
        if t.ndim == 0 or t.shape[0] != b:
            raise OutputError(f"a branch output field has shape {tuple(t.shape)} in a batch of {b}: every "
                              "output tensor must have the batch dimension first")
    return torch.cat([t.reshape(b, -1).to(dtype) for t in pieces], dim=1)


def _build(layout: Layout, fields: list[Tensor]) -> Any:
    if layout.kind == "tensor":
        return fields.pop(0)
    values = [_build(child, fields) for child in layout.children]
    if layout.kind == "dict":
        return dict(zip(layout.keys, values, strict=True))
    if layout.kind == "namedtuple":
        return layout.out_type(*values)
    return layout.out_type(values) if layout.out_type is not None else tuple(values)


def unpack(packed: Tensor, layouts: Sequence[Layout]) -> list[Any]:
    """Inverse of :func:`pack`: ``[B, sum of widths]`` -> one output per layout, in its structure
    (differentiable views; fields in the wire dtype)."""
    b = packed.shape[0]
    leaves = [leaf for lay in layouts for leaf in lay.leaves()]
    chunks = packed.split([math.prod(leaf.shape) for leaf in leaves], dim=1)
    fields = [c.reshape(b, *leaf.shape) for c, leaf in zip(chunks, leaves, strict=True)]
    return [_build(lay, fields) for lay in layouts]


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
    gloo-with-CUDA mode). Without a process group (one process) :meth:`all_reduce` is the identity."""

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
        if not dist.is_initialized():
            return tensor
        t = tensor.to(self.reduce_device)
        dist.all_reduce(t, group=group)
        return t.to(tensor.device, non_blocking=True) if t.device != tensor.device else t


__all__ = ["Layout", "Link", "OutputError", "Pending", "pack", "unpack", "wire_dtype"]
