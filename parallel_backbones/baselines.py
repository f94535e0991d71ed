"""The devkit's MTP and CoverNet behind ParallelNet's interface.

Both adapters take ``forward(images [B, 1, 3, H, W] uint8|float, state [B, 3]) -> (trajectories
[B, K, 12, 2], logits [B, K])`` (with ``model.state_history`` the state is [B, 3 + 16], the agent's past
beside its state, and the devkit layer that takes the state is that much wider): one image, the stacked
full raster (e.g. the layer ``drivable+lane+ped_crossing+walkway+agents``), exactly what the devkit models
were designed for.

- ``MTPAdapter`` wraps ``nuscenes.prediction.models.mtp.MTP`` unchanged (its backbone is the devkit's
  ``MobileNetBackbone`` at width 1; other widths use the same torchvision MobileNetV2 features at that
  width). In eval mode the devkit returns softmax probabilities; the adapter returns their log, which
  ranks modes identically.
- ``CoverNetAdapter`` wraps ``nuscenes.prediction.models.covernet.CoverNet`` unchanged (note: the devkit
  applies a ReLU after the last layer, so its logits are >= 0) with a fixed trajectory set built by
  ``greedy_epsilon_cover`` from the training futures (the CoverNet paper's sets at eps 2/4/8 m cannot be
  downloaded here). ``forward`` returns the ``num_modes`` most likely set members; ``lattice_logits``
  returns all logits, and ``lattice_loss`` the devkit's ``ConstantLatticeLoss`` (cross entropy to the
  closest member by mean pointwise L2), vectorised.
"""

from __future__ import annotations

import numpy as np
import torch
from nuscenes.prediction.models.backbone import MobileNetBackbone
from nuscenes.prediction.models.covernet import CoverNet
from nuscenes.prediction.models.mtp import MTP
from torch import nn
from torch.nn import functional as F

from fusion.hypothesis_fusion import pick_modes
from parallel_backbones.branch import HORIZON, MobileNetFeatures, images_to_float
from parallel_backbones.config import ModelConfig


def _backbone(width_mult: float) -> nn.Module:
    """The devkit's backbone at width 1, else the same MobileNetV2 features at ``width_mult``. Returned in
    eval mode: the devkit probes the feature size with a batch of one, which BatchNorm refuses in training
    mode on small rasters (the adapters switch back to training mode)."""
    net = MobileNetBackbone("mobilenet_v2") if width_mult == 1.0 else MobileNetFeatures(width_mult)
    return net.eval()


def _single_image(images: torch.Tensor, name: str) -> torch.Tensor:
    if images.ndim == 5:
        if images.shape[1] != 1:
            raise ValueError(f"{name} takes one image per sample (the stacked full raster); got "
                             f"{images.shape[1]} layers. Use a single layer such as "
                             "'drivable+lane+ped_crossing+walkway+agents'")
        images = images[:, 0]
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"{name}: images must be [B, 1, 3, H, W], got {tuple(images.shape)}")
    return images_to_float(images)


class MTPAdapter(nn.Module):
    """The devkit MTP with C = ``num_candidates`` (default K) modes.

    forward(images [B, 1, 3, H, W], state [B, 3]) -> training mode: all C modes (traj [B, C, 12, 2],
    logits [B, C]: the MTP loss picks its best mode among them); eval mode: K of them (traj [B, K, 12, 2],
    logits [B, K]) by ``model.fusion_readout`` (``fusion.hypothesis_fusion.pick_modes``; ``top``: the K
    most likely; with C = K another readout reorders the same modes), as ParallelNet's ``select`` fusion
    returns K of its N x K_b hypotheses.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.config = cfg
        self.num_modes = cfg.num_modes
        self.num_candidates = cfg.num_candidates or cfg.num_modes
        self.mtp = MTP(_backbone(cfg.width_mult), self.num_candidates, n_hidden_layers=cfg.hidden,
                       input_shape=(3, cfg.image_size, cfg.image_size))
        if cfg.state_dim != 3:  # model.state_history: the past beside the state, into the same layer
            fc1 = self.mtp.fc1
            self.mtp.fc1 = nn.Linear(fc1.in_features - 3 + cfg.state_dim, fc1.out_features)
        self.train()

    def forward(self, images: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.mtp(_single_image(images, "MTP"), state.float())
        c = self.num_candidates
        traj = out[:, :-c].reshape(out.shape[0], c, HORIZON, 2)
        scores = out[:, -c:]
        if self.training:
            return traj, scores
        # the devkit returns softmax probabilities in eval mode: their log ranks the modes the same
        scores = torch.log(scores.clamp_min(torch.finfo(scores.dtype).tiny))
        if self.config.fusion_readout == "top" and c == self.num_modes:
            return traj, scores  # the devkit's own order
        return pick_modes(traj, scores, self.num_modes, self.config.fusion_readout, self.config.fusion_radius)


READOUT_CANDIDATES = 8  # CoverNet: by default a readout other than top picks K of the 8 K most likely


class CoverNetAdapter(nn.Module):
    """The devkit CoverNet over a fixed trajectory set ``lattice`` [M, 12, 2] (a buffer saved with the model).

    forward(images [B, 1, 3, H, W], state [B, 3]) -> (the top ``num_modes`` set members [B, K, 12, 2],
    their logits [B, K]).
    """

    def __init__(self, cfg: ModelConfig, lattice: torch.Tensor) -> None:
        super().__init__()
        lattice = torch.as_tensor(lattice, dtype=torch.float32)
        if lattice.ndim != 3 or lattice.shape[1:] != (HORIZON, 2) or lattice.shape[0] < 1:
            raise ValueError(f"lattice must be [M, {HORIZON}, 2] with M >= 1, got {tuple(lattice.shape)}")
        self.config = cfg
        self.num_modes = min(cfg.num_modes, lattice.shape[0])
        self.register_buffer("lattice", lattice.clone())
        self.covernet = CoverNet(_backbone(cfg.width_mult), lattice.shape[0], n_hidden_layers=[cfg.hidden],
                                 input_shape=(3, cfg.image_size, cfg.image_size))
        if cfg.state_dim != 3:  # model.state_history: the past beside the state, into the same layer
            first = self.covernet.head[0]
            self.covernet.head[0] = nn.Linear(first.in_features - 3 + cfg.state_dim, first.out_features)
        self.train()

    def lattice_logits(self, images: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """-> logits over the whole set [B, M]."""
        return self.covernet(_single_image(images, "CoverNet"), state.float())

    def lattice_loss(self, logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The devkit's ConstantLatticeLoss, vectorised.

        logits [B, M], target [B, 12, 2] -> (loss, label [B])."""
        d = torch.linalg.vector_norm(self.lattice.unsqueeze(0) - target.unsqueeze(1), dim=-1).mean(-1)
        label = d.argmin(dim=1)
        return F.cross_entropy(logits, label), label

    def read_out(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The K modes of the set's logits [B, M] -> (trajectories [B, K, 12, 2], logits [B, K]).

        The K most likely members; in eval mode with ``model.fusion_readout`` other than ``top``, the
        readout's K of the ``model.num_candidates`` (default ``READOUT_CANDIDATES`` x K) most likely
        (``pick_modes``).
        """
        k, readout = self.num_modes, "top" if self.training else self.config.fusion_readout
        n = k if readout == "top" else self.config.num_candidates or READOUT_CANDIDATES * k
        n = min(logits.shape[1], n)  # candidates
        cand, idx = logits.topk(n, dim=1)
        return pick_modes(self.lattice[idx], cand, k, readout, self.config.fusion_radius)

    def forward(self, images: torch.Tensor, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.read_out(self.lattice_logits(images, state))


def trajectory_distance_max(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Max over time of the pointwise L2 distance (the CoverNet paper's metric). [n,T,2],[m,T,2] -> [n,m]."""
    return torch.linalg.vector_norm(a.unsqueeze(1) - b.unsqueeze(0), dim=-1).amax(dim=-1)


def greedy_epsilon_cover(futures: np.ndarray | torch.Tensor, eps: float, max_candidates: int = 6000,
                         seed: int = 0) -> torch.Tensor:
    """A trajectory set covering ``futures`` [N, 12, 2]: every future lies within ``eps`` metres (max
    pointwise distance) of some member. Greedy set cover as in the CoverNet paper: repeatedly add the
    candidate that covers the most still-uncovered futures. Candidates and covered points are the
    futures themselves (a random subset of ``max_candidates`` when there are more). -> [M, 12, 2] float32,
    members in the order chosen (most covering first).
    """
    fut = torch.as_tensor(np.asarray(futures), dtype=torch.float32)
    if fut.ndim != 3 or fut.shape[1:] != (HORIZON, 2) or fut.shape[0] == 0:
        raise ValueError(f"futures must be a non-empty [N, {HORIZON}, 2] array, got {tuple(fut.shape)}")
    fut = fut[torch.isfinite(fut).all(dim=(1, 2))]
    if eps <= 0:
        raise ValueError(f"eps must be > 0 metres, got {eps}")
    if fut.shape[0] > max_candidates:
        g = torch.Generator().manual_seed(seed)
        fut = fut[torch.randperm(fut.shape[0], generator=g)[:max_candidates]]
    n = fut.shape[0]
    cover = torch.empty(n, n, dtype=torch.bool)
    for s in range(0, n, 256):
        cover[s:s + 256] = trajectory_distance_max(fut[s:s + 256], fut) <= eps
    cov = cover.numpy()
    counts = cov.sum(axis=1).astype(np.int64)
    uncovered = np.ones(n, dtype=bool)
    chosen: list[int] = []
    while uncovered.any():
        j = int(np.argmax(counts))
        chosen.append(j)
        newly = cov[j] & uncovered
        uncovered &= ~newly
        counts -= cov[newly].sum(axis=0)  # the relation is symmetric
    return fut[torch.tensor(chosen)].clone()
