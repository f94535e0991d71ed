"""Batches and branch inputs as nested structures: a tensor, a tuple / NamedTuple / list, or a dict of them.

    rows = batch_rows(batch)                    # the leading dimension of its first tensor
    micro = split_rows(batch, 2, rows)          # two structures, each with about rows / 2 rows
    out = call_branch(branch, inputs)           # branch(x), branch(*x) or branch(**x)

A tensor whose first dimension is the batch's ``rows`` is cut along it; anything else (other tensors,
strings, numbers, ``None``) is handed to every piece whole.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn


def map_tensors(fn: Callable[[Tensor], Any], x: Any) -> Any:
    """``x`` with ``fn`` applied to every tensor in it (same structure)."""
    if isinstance(x, Tensor):
        return fn(x)
    if isinstance(x, Mapping):
        return {k: map_tensors(fn, v) for k, v in x.items()}
    if isinstance(x, tuple) and hasattr(type(x), "_fields"):
        return type(x)(*(map_tensors(fn, v) for v in x))
    if isinstance(x, tuple | list):
        return type(x)(map_tensors(fn, v) for v in x)
    return x


def first_tensor(x: Any) -> Tensor | None:
    """The first tensor of ``x`` (depth first, in order), ``None`` without one."""
    if isinstance(x, Tensor):
        return x
    values = x.values() if isinstance(x, Mapping) else x if isinstance(x, tuple | list) else ()
    for v in values:
        t = first_tensor(v)
        if t is not None:
            return t
    return None


def batch_rows(batch: Any) -> int:
    """The batch size: the leading dimension of the batch's first tensor.

    :raises ValueError: a batch without a tensor with a batch dimension."""
    t = first_tensor(batch)
    if t is None or t.ndim == 0:
        raise ValueError("the batch holds no tensor with a batch dimension; give tensors [B, ...] (a dict, "
                         "tuple or tensor)")
    return int(t.shape[0])


def split_rows(x: Any, m: int, rows: int) -> list[Any]:
    """``x`` cut into ``min(m, rows)`` pieces along the batch dimension (``torch.tensor_split``)."""
    m = max(1, min(m, rows))
    pieces = [map_tensors(lambda t, i=i: torch.tensor_split(t, m)[i] if t.ndim and t.shape[0] == rows
                          else t, x) for i in range(m)]
    return pieces


def take_rows(x: Any, n: int, rows: int) -> Any:
    """The first ``n`` rows of every batch-first tensor of ``x``."""
    return map_tensors(lambda t: t[:n] if t.ndim and t.shape[0] == rows else t, x)


def to_device(x: Any, device: torch.device) -> Any:
    """``x`` with every tensor on ``device`` (copies from pinned memory overlap with queued work)."""
    return map_tensors(lambda t: t.to(device, non_blocking=True), x)


def call_branch(branch: nn.Module, inputs: Any) -> Any:
    """``branch(inputs)`` for a tensor, ``branch(*inputs)`` for a tuple or list, ``branch(**inputs)`` for a
    dict."""
    if isinstance(inputs, Mapping):
        return branch(**inputs)
    if isinstance(inputs, tuple | list) and not hasattr(type(inputs), "_fields"):
        return branch(*inputs)
    return branch(inputs)


def cat_rows(parts: Sequence[Any]) -> Any:
    """Structures of the same shape concatenated along the batch dimension (the inverse of
    :func:`split_rows` for outputs); ``None`` stays ``None``."""
    first = parts[0]
    if first is None:
        return None
    if isinstance(first, Tensor):
        return torch.cat(list(parts)) if len(parts) > 1 else first
    if isinstance(first, Mapping):
        return {k: cat_rows([p[k] for p in parts]) for k in first}
    if isinstance(first, tuple) and hasattr(type(first), "_fields"):
        return type(first)(*(cat_rows([p[i] for p in parts]) for i in range(len(first))))
    if isinstance(first, tuple | list):
        return type(first)(cat_rows([p[i] for p in parts]) for i in range(len(first)))
    return first


__all__ = ["batch_rows", "call_branch", "cat_rows", "first_tensor", "map_tensors", "split_rows",
           "take_rows", "to_device"]
