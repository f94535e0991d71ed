"""What a model costs and how many candidates its readout chooses from, so that a table can say what a
comparison holds equal.

    cost = model_cost(model, image_size=64)
    # ModelCost(parameters=..., train_flops_per_sample=..., candidates=20, lattice_size=None)

``train_flops_per_sample`` is counted, not estimated: ``torch.utils.flop_counter.FlopCounterMode`` over one
training-mode forward and backward of a batch of two samples (BatchNorm needs two), divided by two. It
counts the matrix multiplications and convolutions (what dominates these models), not elementwise ops.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from parallel_backbones.config import ModelConfig


@dataclass(frozen=True)
class ModelCost:
    """``parameters``: trainable parameters; ``train_flops_per_sample``: forward + backward FLOPs of one
    training sample; ``candidates``: how many modes the eval-mode readout chooses its K from;
    ``lattice_size``: CoverNet's trajectory set size (``None`` for the other models)."""

    parameters: int
    train_flops_per_sample: float
    candidates: int
    lattice_size: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def readout_candidates(cfg: ModelConfig, lattice_size: int | None = None) -> int:
    """How many candidate modes ``cfg``'s readout picks its ``num_modes`` from: ParallelNet's ``select`` (or
    ``refine``) fusion the union of N x K_b hypotheses (``pma``/``mixture`` decode exactly K), MTP its
    ``num_candidates`` modes, CoverNet its whole set under ``top`` and its ``num_candidates`` (default
    8 K) most likely members under another readout."""
    if cfg.arch == "parallelnet":
        union = len(cfg.branch_layers) * cfg.num_branch_modes
        return union if cfg.fusion_decoder in ("select", "refine") else cfg.num_modes
    if cfg.arch == "mtp":
        return cfg.num_candidates or cfg.num_modes
    from parallel_backbones.baselines import READOUT_CANDIDATES

    size = lattice_size or 0
    if cfg.fusion_readout == "top":
        return size
    return min(size, cfg.num_candidates or READOUT_CANDIDATES * cfg.num_modes)


def model_cost(model: nn.Module, image_size: int, lattice_size: int | None = None) -> ModelCost:
    """Count ``model``'s cost (see the module docstring) on a copy of its inputs' shape; the model's
    weights, BatchNorm statistics, gradients and mode are left as they were.

    ``model`` is any model of this project with a ``config`` (``ModelConfig``); images are
    ``[2, n_images, 3, image_size, image_size]`` where ``n_images`` is ``len(config.raster_layers)``."""
    from parallel_backbones.engine import model_output

    cfg: ModelConfig = model.config
    was_training = model.training
    buffers = {k: v.clone() for k, v in model.state_dict().items()}
    grads = {n: p.grad for n, p in model.named_parameters()}
    images = torch.zeros(2, len(cfg.raster_layers), 3, image_size, image_size)
    dev = next(model.parameters()).device
    model.train()
    try:
        with FlopCounterMode(display=False) as counter:
            out = model_output(model, images.to(dev), torch.zeros(2, cfg.state_dim, device=dev))
            loss = out.trajectories.float().square().mean() + out.logits.float().square().mean()
            if out.scores is not None:
                loss = loss + out.scores.float().square().mean()
            loss.backward()
        flops = counter.get_total_flops() / 2
    finally:
        model.load_state_dict(buffers)
        for n, p in model.named_parameters():
            p.grad = grads[n]
        model.train(was_training)
    lattice = getattr(model, "lattice", None)
    size = int(lattice.shape[0]) if lattice is not None else lattice_size
    params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return ModelCost(params, float(flops), readout_candidates(cfg, size), size)




def config_cost(cfg: ModelConfig, lattice_size: int | None = None) -> ModelCost:
    """:func:`model_cost` of a freshly built ``cfg`` model (CoverNet: over a set of ``lattice_size``
    members, which the cost depends on; ``ValueError`` without it)."""
    from parallel_backbones.model import build_model

    lattice = None
    if cfg.arch == "covernet":
        if not lattice_size:
            raise ValueError("CoverNet's cost depends on its trajectory set: give lattice_size")
        lattice = torch.zeros(lattice_size, 12, 2)
    return model_cost(build_model(cfg, lattice), cfg.image_size, lattice_size)


__all__ = ["ModelCost", "config_cost", "model_cost", "readout_candidates"]
