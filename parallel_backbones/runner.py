"""``FanInEngine``: ParallelNet (and any model of its image-stack interface) on the branch-parallel ranks,
as the training loop and the prediction path use it (the ``Engine`` protocol of
``parallel_backbones.engine``).

It is the generic fan-in (``parallel_backbones.fanin.FanIn``, what ``pb.distribute`` builds) with the
image-stack contract filled in: branch ``i`` is called as ``branch(images[:, i], state)`` (a branch
not in ``model.image_branches``, ParallelNet's ``history``, as ``branch(None, state)``) and returns a
NamedTuple of ``[B, ...]`` tensors, the fusion is ``model.fuse(list of outputs)`` and the loss
``loss_fn((trajectories, logits), outputs, target) -> (loss, terms)`` (``ModelLoss.fan_in``). A rank's
``images`` may hold every branch's plane ``[B, N, 3, H, W]`` or only its own ``[B, n_local, ...]`` (a
rank rasterizes only the layers of its branches). The protocol, micro-batches, DDP over dp, autocast and
compile, staged messages (several ranks on one GPU) are ``FanIn``'s (``docs/runner.md``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from parallel_backbones.engine import ModelOutput
from parallel_backbones.fanin import FanIn
from parallel_backbones.placement import Placement, RankRole

LossFn = Callable[[tuple[Tensor, Tensor], list[Any], Tensor], tuple[Tensor, dict[str, Tensor]]]


class FanInEngine:
    """One rank's part of an image-stack fan-in model (ParallelNet).

    Args:
        model: has ``.branches`` (``branch(images [B,3,H,W], state [B,3])`` returns a NamedTuple of
            ``[B, ...]`` tensors) and ``.fuse(list[outputs]) -> (traj, logits)``; every other parameter is
            the fusion's.
        placement: the validated layout; role: this rank's (:meth:`Placement.role_from_mesh`).
        loss_fn: ``loss_fn((traj, logits), hypotheses, target) -> (loss, terms)`` (fusion rank only).
        device, micro_batches, dp_group, autocast, compile_mode: as ``parallel_backbones.fanin.FanIn``.
    """

    def __init__(
        self,
        model: nn.Module,
        placement: Placement,
        role: RankRole,
        loss_fn: LossFn | None,
        device: torch.device,
        micro_batches: int = 1,
        dp_group: Any = None,
        autocast: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext,
        compile_mode: str | None = None,
    ) -> None:
        self.model, self.placement, self.role, self.device = model, placement, role, device
        self.image_loss = loss_fn
        self.core = FanIn(model, self._loss if loss_fn is not None else None, placement, role, device,
                          micro_batches, dp_group, autocast, compile_mode, branch_inputs=self._branch_inputs,
                          fuse=self._fuse)
        self.is_writer = role.is_writer
        self.min_batch = placement.dp
        # the branches that take an image plane (ParallelNet's history branch does not)
        self.imaged = tuple(getattr(model, "image_branches", range(placement.num_branches)))

    # ------------------------------------------------------------------ the image-stack contract
    def _branch_inputs(self, batch: Mapping[str, Any]) -> list[Any]:
        images, held, state = batch["images"], batch["held"], batch["state"]
        return [(images[:, held.index(j)], state) if j in held else (None, state) if j not in self.imaged
                else None for j in range(self.placement.num_branches)]

    def _fuse(self, outputs: list[Any], batch: Any) -> ModelOutput:
        traj, logits = self.model.fuse(outputs)
        return ModelOutput(traj, logits, outputs)

    def _loss(self, prediction: ModelOutput, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        assert self.image_loss is not None
        target = batch["target"].to(self.device, non_blocking=True)
        return self.image_loss((prediction.trajectories, prediction.logits), prediction.hypotheses, target)

    def _batch(self, images: Tensor, state: Tensor, target: Tensor | None = None) -> dict[str, Any]:
        """The generic batch: ``held`` names the branches whose planes ``images`` holds."""
        every = self.imaged
        mine = tuple(i for i in self.role.branches if i in every)
        if images.shape[1] == len(every):
            held: tuple[int, ...] = every
        elif images.shape[1] == len(mine):
            held = mine
        elif not mine:  # a rank without a raster branch (a dedicated fusion rank): it never looks at images
            held = ()
        else:
            raise ValueError(f"images have {images.shape[1]} branch planes; expected {len(every)} (all) or "
                             f"{len(mine)} (this rank's branches {mine})")
        batch = {"images": images, "state": state, "held": held}
        if target is not None:
            batch["target"] = target
        return batch

    # ------------------------------------------------------------------ the Engine protocol
    def train_step(self, images: Tensor, state: Tensor, target: Tensor, global_batch: int | None = None
                   ) -> dict[str, float]:
        """Forward and backward of one dp column batch (images ``[B_col, N or n_local, 3, H, W]``, state
        ``[B_col, 3]``, target ``[B_col, 12, 2]``); -> the global batch's mean loss on every rank, every
        other term on the fusion ranks (``FanIn.step``)."""
        return self.core.step(self._batch(images, state, target), global_batch)

    @torch.no_grad()
    def infer(self, images: Tensor, state: Tensor, return_hypotheses: bool = False
              ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, list[Any]] | None:
        """``(trajectories [B,K,12,2], logits [B,K])`` on the fusion rank (plus the N branch outputs with
        ``return_hypotheses``), ``None`` elsewhere."""
        res = self.core.predict(self._batch(images, state))
        if res is None:
            return None
        out = res[0]
        return (out.trajectories, out.logits, res[1]) if return_hypotheses else (out.trajectories, out.logits)

    def predict(self, images: Tensor, state: Tensor) -> ModelOutput | None:
        """:meth:`infer` with the hypotheses, as a ``ModelOutput`` (fusion ranks; ``None`` elsewhere)."""
        res = self.infer(images, state, return_hypotheses=True)
        return None if res is None else ModelOutput(res[0], res[1], res[2])

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        return self.core.named_parameters()

    def parameters(self) -> list[nn.Parameter]:
        return self.core.parameters()

    def train(self, mode: bool = True) -> FanInEngine:
        self.core.train(mode)
        return self

    def eval(self) -> FanInEngine:
        return self.train(False)

    def column_shard(self, x: Tensor) -> Tensor:
        return self.core.column_shard(x)

    def shard(self, rows: Sequence[int]) -> list[int]:
        return self.core.shard(rows)

    def clip_grad_norm(self, max_norm: float) -> None:
        self.core.clip_grad_norm(max_norm)

    def gather(self, obj: Any) -> list[Any] | None:
        return self.core.gather(obj)

    def share(self, obj: Any) -> Any:
        return self.core.share(obj)

    def checkpoint_state(self, optimizer: torch.optim.Optimizer | None
                         ) -> tuple[dict[str, Tensor], dict[str, Any] | None] | None:
        return self.core.checkpoint_state(optimizer)

    def load_checkpoint_state(self, model_state: Mapping[str, Tensor],
                              optimizer: torch.optim.Optimizer | None = None,
                              optimizer_state: Mapping[str, Any] | None = None) -> None:
        self.core.load_checkpoint_state(model_state, optimizer, optimizer_state)

    def synchronize(self) -> None:
        self.core.synchronize()


__all__ = ["FanInEngine"]
