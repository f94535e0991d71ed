"""One ParallelNet branch: a MobileNetV2 backbone on one rasterized layer plus an MTP-style head.

The head is the devkit MTP head shape: pooled backbone feature (1280) joined to the agent state
(velocity, acceleration, heading-change rate) -> Linear(1283, hidden) -> ReLU -> Linear(hidden, K_b*24 + K_b).
Its output is one "independent hypothesis": K_b trajectories of 12 (x, y) points in the agent frame
(metres, +y = heading) and K_b logits.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

STATE_DIM = 3  # velocity, acceleration, heading change rate
HORIZON = 12  # 6 s at 2 Hz


class BranchOutput(NamedTuple):
    """A branch's hypotheses: trajectories [B, K_b, 12, 2], logits [B, K_b], pooled image feature [B, D]."""

    trajectories: torch.Tensor
    logits: torch.Tensor
    feature: torch.Tensor


def images_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (0..255) -> float32 in [0, 1]; floating images are taken as already in [0, 1]."""
    if images.dtype == torch.uint8:
        return images.float().div_(255.0)
    if not images.is_floating_point():
        raise TypeError(f"images must be uint8 (0..255) or floating point (0..1), got {images.dtype}")
    return images


def mobilenet_feature_dim(width_mult: float) -> int:
    """``MobileNetFeatures(width_mult).out_dim`` without building it (torchvision's rounding of 1280)."""
    v = 1280 * max(1.0, width_mult)
    new = max(8, int(v + 4) // 8 * 8)
    return new + 8 if new < 0.9 * v else new


class MobileNetFeatures(nn.Module):
    """torchvision MobileNetV2 (random init) convolutional features, global-average pooled.

    images [B, 3, H, W] float -> [B, out_dim] (out_dim = 1280 for width_mult <= 1).
    """

    def __init__(self, width_mult: float = 1.0) -> None:
        super().__init__()
        from torchvision.models import mobilenet_v2  # here: torchvision takes seconds to import

        net = mobilenet_v2(weights=None, width_mult=width_mult)
        self.features = net.features
        self.out_dim = int(net.last_channel)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.features(images).mean(dim=(2, 3))


class Branch(nn.Module):
    """MobileNetV2 backbone + two fully connected layers -> ``BranchOutput``.

    forward(images [B, 3, H, W] uint8 or float in [0, 1], state [B, 3]) -> BranchOutput(
    trajectories [B, num_modes, 12, 2], logits [B, num_modes], feature [B, 1280]).

    The trajectory outputs are multiplied by ``traj_scale`` metres (1 = the devkit head exactly): with
    targets tens of metres long, predicting in units of 10 m lets the head reach them in a few steps
    instead of hundreds (a fixed re-parametrisation; the head's shape is the devkit's). With
    ``head_init="scaled"`` the trajectory rows of the last layer start at PyTorch's default initialisation
    divided by ``traj_scale``, so the first predictions carry the devkit head's sub-metre noise instead of
    ``traj_scale`` times it: with the default, each of the 24 outputs starts as independent noise of several
    metres (a zig-zag that training must first undo).
    """

    def __init__(self, num_modes: int, width_mult: float = 1.0, hidden: int = 4096, horizon: int = HORIZON,
                 layer_name: str = "", traj_scale: float = 1.0, head_init: str = "default",
                 state_dim: int = STATE_DIM) -> None:
        super().__init__()
        self.state_dim = state_dim  # the leading state_dim entries of the state vector are used
        if num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {num_modes}")
        self.layer_name = layer_name
        self.num_modes = num_modes
        self.horizon = horizon
        self.traj_scale = float(traj_scale)
        self.backbone = MobileNetFeatures(width_mult)
        self.feature_dim = self.backbone.out_dim
        self.fc1 = nn.Linear(self.feature_dim + state_dim, hidden)
        self.fc2 = nn.Linear(hidden, num_modes * horizon * 2 + num_modes)
        if head_init == "scaled":  # the initial trajectories get the devkit head's sub-metre noise
            with torch.no_grad():
                self.fc2.weight[:-num_modes].div_(self.traj_scale)
                self.fc2.bias[:-num_modes].div_(self.traj_scale)
        elif head_init != "default":
            raise ValueError(f"head_init={head_init!r} is not valid; choose default or scaled")

    def forward(self, images: torch.Tensor, state: torch.Tensor) -> BranchOutput:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"branch {self.layer_name!r}: images must be [B, 3, H, W], "
                             f"got {tuple(images.shape)}")
        feature = self.backbone(images_to_float(images))
        st = state[:, : self.state_dim].to(feature.dtype)
        x = torch.relu(self.fc1(torch.cat([feature, st], dim=1)))
        out = self.fc2(x)
        k = self.num_modes
        traj = out[:, :-k].reshape(out.shape[0], k, self.horizon, 2) * self.traj_scale
        return BranchOutput(traj, out[:, -k:], feature)


class HistoryBranch(nn.Module):
    """The vector branch over the agent's past: an MLP over the state vector (kinematic state and the past
    (x, y, relative heading, valid) of each of ``steps`` steps, ``data.dataset.PredictionDataset`` with
    ``history``) -> ``BranchOutput`` like a raster branch's, far cheaper.

    forward(images (ignored, may be None), state [B, 3 + 4 steps]) -> BranchOutput(trajectories
    [B, num_modes, 12, 2] metres, logits [B, num_modes], feature [B, feature_dim]).
    """

    def __init__(self, num_modes: int, feature_dim: int, steps: int, width: int = 128,
                 horizon: int = HORIZON, traj_scale: float = 1.0, layer_name: str = "history") -> None:
        super().__init__()
        if num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {num_modes}")
        self.layer_name, self.num_modes, self.horizon = layer_name, num_modes, horizon
        self.traj_scale, self.feature_dim = float(traj_scale), feature_dim
        self.state_dim = STATE_DIM + 4 * steps
        self.encoder = nn.Sequential(nn.Linear(self.state_dim, width), nn.ReLU(), nn.Linear(width, width),
                                     nn.ReLU())
        self.feature = nn.Linear(width, feature_dim)
        self.head = nn.Linear(width, num_modes * horizon * 2 + num_modes)

    def forward(self, images: torch.Tensor | None, state: torch.Tensor) -> BranchOutput:
        if state.ndim != 2 or state.shape[1] != self.state_dim:
            raise ValueError(f"the history branch takes state [B, {self.state_dim}] (the state and the "
                             f"agent's past; build the dataset with history), got {tuple(state.shape)}")
        z = self.encoder(state)
        out = self.head(z)
        k = self.num_modes
        traj = out[:, :-k].reshape(out.shape[0], k, self.horizon, 2) * self.traj_scale
        return BranchOutput(traj, out[:, -k:], self.feature(z))
