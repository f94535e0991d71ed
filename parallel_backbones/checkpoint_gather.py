"""The whole model's checkpoint state gathered from the ranks of a branch-parallel job.

    state = gather_checkpoint_state(engine, optimizer)   # collective; (model, optimizer) on rank 0
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, Protocol

import torch
import torch.distributed as dist
from torch import Tensor, nn

from parallel_backbones.checkpoint import optimizer_state_by_name
from parallel_backbones.placement import RankRole


class PlacedModel(Protocol):
    """What the gather needs of a rank's engine (``parallel_backbones.runner.FanInEngine``): its role,
    the whole model it placed parts of, and its own parameters under the single-process names."""

    role: RankRole
    model: nn.Module

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]: ...


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def gather_checkpoint_state(
    engine: PlacedModel, optimizer: torch.optim.Optimizer | None
) -> tuple[dict[str, Tensor], dict[str, Any] | None] | None:
    """Collective: every branch's and the fusion's weights (and name-keyed optimizer state) on rank 0.

    dp column 0 contributes (its replicas are identical); returns ``(model_state, optimizer_state)`` on
    global rank 0 in the single-process layout (``branches.{i}.*`` from the ranks holding branch ``i``,
    every other key from the fusion rank), ``None`` elsewhere. Without a process group: this process's.
    """
    role, model = engine.role, engine.model
    mine = None
    if role.dp_coord == 0:
        prefixes = tuple(f"branches.{i}." for i in role.branches)
        state = {k: v for k, v in model.state_dict().items()
                 if k.startswith(prefixes) or (role.is_fusion and not k.startswith("branches."))}
        opt = optimizer_state_by_name(optimizer, engine.named_parameters()) if optimizer is not None else None
        mine = _to_cpu((state, opt))
    parts: list[Any] | None = [mine]
    if dist.is_initialized():
        parts = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
        dist.gather_object(mine, parts, dst=0)
    if parts is None:
        return None
    model_state: dict[str, Tensor] = {}
    opt_state: dict[str, Any] = {"state": {}, "param_groups": []}
    for part in parts:
        if part is None:
            continue
        model_state.update(part[0])
        if part[1] is not None:
            opt_state["state"].update(part[1]["state"])
            for g, group in enumerate(part[1]["param_groups"]):
                if g == len(opt_state["param_groups"]):
                    opt_state["param_groups"].append({**group, "params": []})
                opt_state["param_groups"][g]["params"].extend(group["params"])
    expected = set(model.state_dict())
    if set(model_state) != expected:
        missing = sorted(expected - set(model_state))[:5]
        raise RuntimeError(f"checkpoint gather is incomplete; missing {missing}")
    order = {n: i for i, (n, _) in enumerate(model.named_parameters())}
    for group in opt_state["param_groups"]:
        group["params"].sort(key=lambda n: order[n])
    ordered = {k: model_state[k] for k in model.state_dict()}
    return ordered, (opt_state if optimizer is not None else None)


__all__ = ["PlacedModel", "gather_checkpoint_state"]
