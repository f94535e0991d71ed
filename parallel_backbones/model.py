"""ParallelNet: one MobileNetV2 branch per rasterized layer, fused by a Set Transformer.

    model = ParallelNet(ModelConfig(branch_layers=["drivable+lane", "lane+agents", "drivable", "agents"]))
    traj, logits = model(images, state)   # images [B, N, 3, H, W] uint8|float, state [B, 3]

The fusion treats the union of all branches' hypotheses as a set: each element is one hypothesis
(its 12 x 2 trajectory divided by ``traj_scale`` (10 m), and its branch-normalised log-confidence)
embedded to ``fusion_dim``, plus a learned embedding of the branch it came from and, optionally, a
projection of that branch's pooled image feature. ``fusion_layers`` SAB blocks (ISAB with
``fusion_inducing`` > 0) encode the set, PMA with K learned seeds pools it to the K output modes, one
more SAB lets the modes see each other, and linear heads decode each mode's trajectory and logit. The
model imports no torch.distributed: the distributed runner places ``model.branches[i]`` on their own
devices and calls ``model.fuse``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from data.index import HISTORY_BRANCH, HISTORY_STEPS
from fusion.hypothesis_fusion import HypothesisFusion
from parallel_backbones.branch import Branch, BranchOutput, HistoryBranch, mobilenet_feature_dim
from parallel_backbones.config import ModelConfig
from parallel_backbones.executors import run_branches

__all__ = ["ModelConfig", "ParallelNet", "HypothesisFusion", "build_fusion", "build_model"]


class ParallelNet(nn.Module):
    """Branches (one per ``cfg.branch_layers`` entry) + ``HypothesisFusion``.

    forward(images [B, N_img, 3, H, W] uint8 (0..255) or float (0..1), state [B, cfg.state_dim])
    -> (trajectories [B, K, 12, 2] in the agent frame, logits [B, K]). ``N_img`` counts the raster
    branches (``image_branches``); a ``history`` branch (``HistoryBranch``) reads the agent's past from
    ``state`` instead. ``branch_executor`` (``parallel_backbones.executors``) is how one process runs the
    raster branches. ``branch_inputs`` / ``fuse(outputs, batch)`` are the ``pb.distribute`` contract.
    """

    def __init__(self, cfg: ModelConfig, branch_executor: str = "auto") -> None:
        super().__init__()
        if not cfg.branch_layers:
            raise ValueError("ParallelNet needs at least one branch layer (model.branch_layers is empty)")
        self.config = cfg
        self.branch_executor = branch_executor  # how the branches run here (not architecture; docs/gpu.md)
        self.branch_layers = list(cfg.branch_layers)
        state_dim = cfg.state_dim if cfg.state_history else 3
        self.image_branches = [i for i, n in enumerate(cfg.branch_layers) if n != HISTORY_BRANCH]
        feature_dim = mobilenet_feature_dim(cfg.width_mult) if len(self.image_branches) < len(
            cfg.branch_layers) else 0
        self.branches = nn.ModuleList(
            HistoryBranch(cfg.num_branch_modes, feature_dim, HISTORY_STEPS, traj_scale=cfg.traj_scale)
            if name == HISTORY_BRANCH else
            Branch(cfg.num_branch_modes, cfg.width_mult, cfg.hidden, layer_name=name,
                   traj_scale=cfg.traj_scale, head_init=cfg.head_init, state_dim=state_dim)
            for name in cfg.branch_layers)
        self.fusion = build_fusion(cfg, self.branches[self.image_branches[0]].feature_dim)

    def _check(self, images: torch.Tensor, state: torch.Tensor) -> None:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, N, 3, H, W], got {tuple(images.shape)}")
        if images.shape[1] != len(self.image_branches):
            kind = " raster" if len(self.image_branches) < len(self.branches) else ""
            raise ValueError(f"images have {images.shape[1]} layers but the model has "
                             f"{len(self.image_branches)}{kind} branches ({self.branch_layers}); build the "
                             "dataset with the same branch names")
        dim = self.config.state_dim
        if state.shape != (images.shape[0], dim):
            fix = "; build the dataset with the agent's history" if dim > 3 else ""
            raise ValueError(f"state must be [B, {dim}] = [{images.shape[0]}, {dim}], got "
                             f"{tuple(state.shape)}{fix}")

    def forward_with_hypotheses(self, images: torch.Tensor, state: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor, list[BranchOutput]]:
        """-> (trajectories [B, K, 12, 2], logits [B, K], per-branch ``BranchOutput`` list)."""
        self._check(images, state)
        raster = [self.branches[i] for i in self.image_branches]
        hyps: list[BranchOutput] = [None] * len(self.branches)  # type: ignore[list-item]
        for i, out in zip(self.image_branches, run_branches(raster, images, state, self.branch_executor),
                          strict=True):
            hyps[i] = out
        for i, branch in enumerate(self.branches):
            if i not in self.image_branches:
                hyps[i] = branch(None, state)
        traj, logits = self.fuse(hyps)
        return traj, logits, hyps

    def branch_inputs(self, batch: dict[str, torch.Tensor]) -> list[tuple[torch.Tensor | None, ...]]:
        """``batch`` (``images`` [B, N_img, 3, H, W], ``state``) -> each branch's ``(image, state)``."""
        images, state = batch["images"], batch["state"]
        planes = {i: k for k, i in enumerate(self.image_branches)}
        return [(images[:, planes[i]] if i in planes else None, state) for i in range(len(self.branches))]

    def fuse(self, hypotheses: Sequence[BranchOutput], batch: object = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """The fusion alone: N ``BranchOutput`` -> (trajectories [B, K, 12, 2], logits [B, K])."""
        return self.fusion(hypotheses)

    def forward(self, images: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        traj, logits, _ = self.forward_with_hypotheses(images, state)
        return traj, logits


def build_fusion(cfg: ModelConfig, feature_dim: int) -> HypothesisFusion:
    """ParallelNet's fusion for ``cfg`` (freshly initialised), over branches whose pooled features are
    ``feature_dim`` wide; ``ParallelNet`` builds its own with it, ``launch.evaluation.probe`` a fresh copy."""
    return HypothesisFusion(len(cfg.branch_layers), cfg.num_modes, feature_dim, cfg.fusion_dim,
                            cfg.fusion_heads, cfg.fusion_layers, cfg.fusion_inducing, cfg.fusion_use_feature,
                            cfg.fusion_layer_norm, traj_scale=cfg.traj_scale, decoder=cfg.fusion_decoder,
                            num_branch_modes=cfg.num_branch_modes, readout=cfg.fusion_readout,
                            radius=cfg.fusion_radius)


def build_model(cfg: ModelConfig, lattice: torch.Tensor | None = None, branch_executor: str = "auto"
                ) -> nn.Module:
    """The model named by ``cfg.arch``. CoverNet needs its trajectory set ``lattice`` [M, 12, 2];
    ``branch_executor``: how ParallelNet runs its branches in one process (``gpu.branch_executor``)."""
    cfg.validate()
    if cfg.arch == "parallelnet":
        return ParallelNet(cfg, branch_executor=branch_executor)
    from parallel_backbones.baselines import CoverNetAdapter, MTPAdapter

    if cfg.arch == "mtp":
        return MTPAdapter(cfg)
    if lattice is None:
        raise ValueError("CoverNet needs a trajectory set: build it with "
                         "parallel_backbones.baselines.greedy_epsilon_cover(training futures, eps)")
    return CoverNetAdapter(cfg, lattice)
