"""The Engine protocol: what the training loop and the prediction path ask of a placed model.

    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), device)         # one process
    engine = FanInEngine(model, placement, role, loss.fan_in, device, ...)      # branch-parallel ranks

``launch.training.fit.fit`` and ``launch.training.predict`` drive either one through this protocol only, so
they never know which layout runs (as torchtitan's train loop never knows which parallelism is on): a
training step returns the loss terms already reduced over the ranks, ``predict`` returns the fused output
with every branch's hypotheses on the processes that hold the fusion, and the checkpoint state comes back in
the single-process layout (``branches.{i}.*``, ``fusion.*``) on the writer, whatever the placement.

This module also holds what turns a model's output into its training loss (:class:`ModelLoss`) for
ParallelNet and the devkit baselines; it imports no ``torch.distributed``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any, NamedTuple, Protocol

import torch
from torch import Tensor, nn

from fusion.losses import LossConfig, total_loss
from parallel_backbones.branch import BranchOutput
from parallel_backbones.checkpoint import (
    CheckpointError,
    load_optimizer_state_by_name,
    optimizer_state_by_name,
)
from parallel_backbones.model import ParallelNet

Terms = dict[str, float]


class ModelOutput(NamedTuple):
    """A model's predictions for a batch of B agents.

    trajectories [B, K, 12, 2] (agent frame, metres), logits [B, K]; hypotheses: ParallelNet's N branch
    outputs (``BranchOutput``: trajectories [B, K_b, 12, 2], logits [B, K_b], feature [B, D]), ``None`` for
    the baselines; scores: CoverNet's logits over its whole trajectory set [B, M] (its loss needs them).
    """

    trajectories: Tensor
    logits: Tensor
    hypotheses: list[BranchOutput] | None = None
    scores: Tensor | None = None


def _is_covernet(model: nn.Module) -> bool:
    """Whether ``model`` is the CoverNet adapter; ``parallel_backbones.baselines`` (which imports the
    devkit's models and torchvision, seconds a process) is imported only by whoever builds a baseline, so a
    model can be one only once that module is loaded."""
    baselines = sys.modules.get("parallel_backbones.baselines")
    return baselines is not None and isinstance(model, baselines.CoverNetAdapter)


def clip_grads(
    grads: Sequence[Tensor],
    max_norm: float,
    device: torch.device,
    all_reduce: Callable[[Tensor], Tensor] | None = None,
    count: bool = True,
) -> None:
    """Scale ``grads`` in place so that the L2 norm of all of them is at most ``max_norm``: the rule of
    ``torch.nn.utils.clip_grad_norm_`` (coefficient ``max_norm / (norm + 1e-6)`` when below 1), with the
    squares summed in float64 so that a sum split over processes (``all_reduce(t)`` returns the sum of
    every process's ``t``; a process with ``count=False`` holds replicas counted elsewhere) gives one
    process's coefficient."""
    sq = torch.zeros(1, device=device, dtype=torch.float64)
    if count and grads:
        sq += sum(g.detach().double().pow(2).sum() for g in grads)
    if all_reduce is not None:
        sq = all_reduce(sq)
    coef = max_norm / (float(sq.sqrt()) + 1e-6)
    if coef < 1:
        for g in grads:
            g.mul_(coef)


def _float32(output: ModelOutput) -> ModelOutput:
    """``output`` with every tensor (the hypotheses' fields too) in float32."""
    hyps = output.hypotheses
    if hyps is not None:
        hyps = [type(h)(*(f.float() for f in h)) for h in hyps]
    scores = output.scores.float() if output.scores is not None else None
    return ModelOutput(output.trajectories.float(), output.logits.float(), hyps, scores)


def host_terms(terms: Mapping[str, Tensor]) -> Terms:
    """Loss terms (device tensors) as floats, read to the host in one synchronisation."""
    keys = list(terms)
    values = torch.stack([torch.as_tensor(terms[k]).detach().float().mean() for k in keys]).tolist()
    return dict(zip(keys, values, strict=True))


def model_output(model: nn.Module, images: Tensor, state: Tensor) -> ModelOutput:
    """Run any model of this project: images [B, N, 3, H, W] uint8|float, state [B, 3] -> ``ModelOutput``."""
    if isinstance(model, ParallelNet):
        traj, logits, hyps = model.forward_with_hypotheses(images, state)
        return ModelOutput(traj, logits, hyps)
    if _is_covernet(model):
        scores = model.lattice_logits(images, state)
        traj, top = model.read_out(scores)
        return ModelOutput(traj, top, None, scores)
    traj, logits = model(images, state)
    return ModelOutput(traj, logits)


class ModelLoss:
    """The training loss of a model's output: ``total_loss`` (fused modes plus, for ParallelNet, the
    branches' auxiliary losses) or, for CoverNet, the devkit's lattice cross-entropy.

    ``loss(output, target [B, 12, 2]) -> (scalar loss, detached terms)``; :meth:`fan_in` is the same loss
    in the contract of ``FanInEngine`` (``loss_fn((traj, logits), hypotheses, target)``).
    """

    def __init__(self, cfg: LossConfig, lattice_loss: Callable[[Tensor, Tensor], Any] | None = None) -> None:
        self.cfg = cfg
        self.lattice_loss = lattice_loss

    @classmethod
    def of(cls, model: nn.Module, cfg: LossConfig) -> ModelLoss:
        """The loss ``model`` trains with under ``cfg``."""
        return cls(cfg, model.lattice_loss if _is_covernet(model) else None)

    @classmethod
    def for_validation(cls, model: nn.Module, cfg: LossConfig) -> ModelLoss:
        """``of(model, cfg)`` with the deterministic best-mode fallback (``closest``), so a validation
        value depends on the model only, not on ``loss.fallback``'s random draws."""
        return cls.of(model, dataclasses.replace(cfg, fallback="closest"))

    def __call__(self, output: ModelOutput, target: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """The loss in float32 whatever the output's dtype (autocast's bf16 outputs are widened, the
        target is never rounded to them, and the best mode is chosen on float32 values)."""
        out = _float32(output)
        device = out.trajectories.device
        target = target.to(device, torch.float32)
        with torch.autocast(device.type, enabled=False):
            if out.scores is not None and self.lattice_loss is not None:
                loss, _ = self.lattice_loss(out.scores, target)
                return loss, {"loss": loss.detach(), "classification": loss.detach()}
            return total_loss((out.trajectories, out.logits), out.hypotheses, target, self.cfg)

    def fan_in(
        self, fused: tuple[Tensor, Tensor], hypotheses: list[Any], target: Tensor
    ) -> tuple[Tensor, dict[str, Tensor]]:
        return self(ModelOutput(fused[0], fused[1], hypotheses), target)


class Engine(Protocol):
    """A model placed on one or more processes, as the training loop and the prediction path use it.

    Every method is called by every process of the job in the same order (some are collectives).
    """

    device: torch.device
    is_writer: bool  # this process writes metrics, checkpoints and the progress bar
    min_batch: int  # the smallest global batch ``train_step`` takes (each data-parallel shard needs a sample)

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """This process's trainable parameters under the single-process names."""
        ...

    def train(self, mode: bool = True) -> Engine: ...

    def eval(self) -> Engine: ...

    def shard(self, rows: Sequence[int]) -> list[int]:
        """This process's rows of a global batch (its data-parallel share; all of them in one process)."""
        ...

    def train_step(
        self, images: Tensor, state: Tensor, target: Tensor, global_batch: int | None = None
    ) -> Terms:
        """Forward and backward of this process's shard (images [b, N, 3, H, W], state [b, 3], target
        [b, 12, 2]); gradients land in ``.grad``. -> the loss terms of the global batch: ``"loss"`` on every
        process, every term on the writer."""
        ...

    def clip_grad_norm(self, max_norm: float) -> None:
        """``clip_grad_norm_`` over the whole model (every parameter counted once)."""
        ...

    def predict(self, images: Tensor, state: Tensor) -> ModelOutput | None:
        """No-gradient forward of a shard: the fused output with the hypotheses where this process holds
        the fusion, ``None`` elsewhere."""
        ...

    def gather(self, obj: Any) -> list[Any] | None:
        """Collect one picklable object of every process on the writer (``None`` elsewhere)."""
        ...

    def share(self, obj: Any) -> Any:
        """The writer's picklable ``obj`` on every process (collective): a decision only the writer can
        make (early stopping reads the validation, which only the writer holds) taken by all."""
        ...

    def checkpoint_state(
        self, optimizer: torch.optim.Optimizer | None
    ) -> tuple[dict[str, Tensor], dict[str, Any] | None] | None:
        """(model state_dict, name-keyed optimizer state) of the whole model on the writer, ``None``
        elsewhere (collective)."""
        ...

    def load_checkpoint_state(
        self,
        model_state: Mapping[str, Tensor],
        optimizer: torch.optim.Optimizer | None = None,
        optimizer_state: Mapping[str, Any] | None = None,
    ) -> None:
        """Load a single-process-layout checkpoint's weights (and this process's optimizer state)."""
        ...

    def synchronize(self) -> None:
        """Wait until every process's queued work is done (for timing)."""
        ...


def load_model_state(model: nn.Module, model_state: Mapping[str, Tensor], what: str = "checkpoint") -> None:
    """``model.load_state_dict`` with a mismatch reported as ``CheckpointError``."""
    try:
        model.load_state_dict(model_state)
    except RuntimeError as e:
        raise CheckpointError(f"{what}: weights do not fit the model ({e})") from None


def load_engine_state(
    engine: Engine,
    model: nn.Module,
    model_state: Mapping[str, Tensor],
    optimizer: torch.optim.Optimizer | None,
    optimizer_state: Mapping[str, Any] | None,
) -> None:
    """A single-process-layout checkpoint into the whole ``model`` behind ``engine`` (whose placed parts
    share its parameters) and the engine's share of the name-keyed optimizer state into ``optimizer``."""
    load_model_state(model, model_state)
    if optimizer is not None and optimizer_state is not None:
        load_optimizer_state_by_name(optimizer, optimizer_state, engine.named_parameters())


class LocalEngine:
    """The whole model in this process on ``device``.

    Args:
        model: any model of this project (already on ``device``, see ``launch.training.gpu.prepare_model``).
        loss: its training loss (:meth:`ModelLoss.of`).
        device: where batches go.
        autocast: a context manager factory wrapped around the training forward and loss (bf16).
    """

    is_writer = True
    min_batch = 1

    def __init__(
        self,
        model: nn.Module,
        loss: ModelLoss,
        device: torch.device,
        autocast: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext,
    ) -> None:
        self.model = model
        self.loss = loss
        self.device = device
        self.autocast = autocast

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        return ((n, p) for n, p in self.model.named_parameters() if p.requires_grad)

    def train(self, mode: bool = True) -> LocalEngine:
        self.model.train(mode)
        return self

    def eval(self) -> LocalEngine:
        return self.train(False)

    def shard(self, rows: Sequence[int]) -> list[int]:
        return list(rows)

    def train_step(
        self, images: Tensor, state: Tensor, target: Tensor, global_batch: int | None = None
    ) -> Terms:
        dev = self.device
        with self.autocast():
            out = model_output(
                self.model, images.to(dev, non_blocking=True), state.to(dev, non_blocking=True)
            )
        loss, terms = self.loss(out, target.to(dev, non_blocking=True))  # float32, outside autocast
        loss.backward()
        return host_terms(terms)

    def clip_grad_norm(self, max_norm: float) -> None:
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        clip_grads(grads, max_norm, self.device)

    @torch.no_grad()
    def predict(self, images: Tensor, state: Tensor) -> ModelOutput:
        return model_output(self.model, images.to(self.device), state.to(self.device))

    def gather(self, obj: Any) -> list[Any]:
        return [obj]

    def share(self, obj: Any) -> Any:
        return obj

    def checkpoint_state(
        self, optimizer: torch.optim.Optimizer | None
    ) -> tuple[dict[str, Tensor], dict[str, Any] | None]:
        state = {k: v.detach().cpu() for k, v in self.model.state_dict().items()}
        opt = (
            optimizer_state_by_name(optimizer, self.model.named_parameters())
            if optimizer is not None
            else None
        )
        return state, opt

    def load_checkpoint_state(
        self,
        model_state: Mapping[str, Tensor],
        optimizer: torch.optim.Optimizer | None = None,
        optimizer_state: Mapping[str, Any] | None = None,
    ) -> None:
        load_engine_state(self, self.model, model_state, optimizer, optimizer_state)

    def synchronize(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)


__all__ = [
    "Engine",
    "LocalEngine",
    "ModelLoss",
    "ModelOutput",
    "load_engine_state",
    "load_model_state",
    "host_terms",
    "model_output",
]
