"""A fan-in model that is not ParallelNet, trained through ``pb.distribute``: two camera-like CNNs of
different widths and a vector MLP, fused by a small MLP, on synthetic data.

    python examples/fanin_toy.py                               # one process, no process group
    torchrun --nproc_per_node 2 examples/fanin_toy.py          # the same script on two ranks
    torchrun --nproc_per_node 3 examples/fanin_toy.py --placement index

Branch inputs of three kinds (a tensor, a tuple, a dict) and outputs of three kinds (a dict, a NamedTuple,
a tensor) reach ``fuse`` in their structure. The wide front camera costs most of the total, so
``placement="auto"`` gives it a rank of its own at W = 2. ``--out FILE`` writes the losses and the final
parameters (``torch.save``) on rank 0. The contract and the placement rule: docs/runner.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import NamedTuple

import torch
from torch import Tensor, nn

import parallel_backbones as pb

BATCH = 16


class RearOut(NamedTuple):
    feature: Tensor  # [B, 8]
    logit: Tensor  # [B, 1]


class Camera(nn.Module):
    """A small CNN over a [B, 3, S, S] image -> {"feature": [B, 16], "score": [B, 1]}."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, width, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
                                 nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width, 17))

    def forward(self, image: Tensor) -> dict[str, Tensor]:
        z = self.net(image)
        return {"feature": z[:, :16], "score": z[:, 16:]}


class RearCamera(nn.Module):
    """A narrow CNN over (image [B, 3, S, S], exposure [B, 1]) -> RearOut."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(1),
                                 nn.Flatten())
        self.head = nn.Linear(5, 9)

    def forward(self, image: Tensor, exposure: Tensor) -> RearOut:
        z = self.head(torch.cat([self.net(image), exposure], 1))
        return RearOut(z[:, :8], z[:, 8:])


class VectorMLP(nn.Module):
    """An MLP over keyword inputs ``speed`` [B, 1] and ``route`` [B, 6] -> [B, 8]."""

    def __init__(self) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(7, 16), nn.Tanh(), nn.Linear(16, 8))

    def forward(self, speed: Tensor, route: Tensor) -> Tensor:
        return self.net(torch.cat([speed, route], 1))


class FanInToy(nn.Module):
    """Three branches of three input kinds, fused into a [B, 2] prediction."""

    def __init__(self) -> None:
        super().__init__()
        self.branches = nn.ModuleList([Camera(width=48), RearCamera(), VectorMLP()])
        self.fusion = nn.Sequential(nn.Linear(16 + 1 + 8 + 1 + 8, 32), nn.ReLU(), nn.Linear(32, 2))

    def branch_inputs(self, batch: dict[str, Tensor]) -> list:
        return [batch["front"], (batch["rear"], batch["exposure"]),
                {"speed": batch["speed"], "route": batch["route"]}]

    def fuse(self, outputs: list, batch: dict[str, Tensor]) -> Tensor:
        front, rear, vec = outputs
        return self.fusion(torch.cat([front["feature"], front["score"], rear.feature, rear.logit, vec], 1))


def loss_fn(prediction: Tensor, batch: dict[str, Tensor]) -> Tensor:
    return nn.functional.mse_loss(prediction, batch["y"].to(prediction.device))


def synthetic_batch(step: int, batch: int = BATCH) -> dict[str, Tensor]:
    """A fixed batch per step: a 32 px front image, a 16 px rear image, vectors, a [B, 2] target."""
    g = torch.Generator().manual_seed(100 + step)
    speed = torch.rand(batch, 1, generator=g)
    route = torch.randn(batch, 6, generator=g)
    front = torch.rand(batch, 3, 32, 32, generator=g)
    return {"front": front, "rear": torch.rand(batch, 3, 16, 16, generator=g),
            "exposure": torch.rand(batch, 1, generator=g), "speed": speed, "route": route,
            "y": torch.cat([speed + route[:, :1], front.mean((1, 2, 3))[:, None]], 1)}


def train(steps: int, placement: str | list = "auto", lr: float = 0.05, seed: int = 0,
          verbose: bool = True) -> tuple[pb.DistributedModel, list[float]]:
    """Plain SGD on ``steps`` synthetic batches through ``pb.distribute``; -> the engine and the losses."""
    torch.manual_seed(seed)  # every rank builds the same model
    engine = pb.distribute(FanInToy(), loss_fn, placement=placement, verbose=verbose)
    opt = torch.optim.SGD(engine.parameters(), lr=lr)
    losses = []
    for step in range(steps):
        losses.append(engine.train_step(engine.column(synthetic_batch(step))))
        opt.step()
        opt.zero_grad()
    return engine, losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--placement", default="auto", help="auto | index | JSON rows such as [[0],[1,2]]")
    parser.add_argument("--out", default="", help="write the losses and final parameters here (rank 0)")
    args = parser.parse_args()
    placement = json.loads(args.placement) if args.placement.startswith("[") else args.placement
    engine, losses = train(args.steps, placement)
    state = engine.full_state_dict()  # every rank calls it; rank 0 gets the whole model
    if engine.is_writer:
        print(f"layout {engine.layout}; losses " + ", ".join(f"{x:.4f}" for x in losses))
        if args.out:
            torch.save({"losses": losses, "layout": engine.layout, "state": state}, Path(args.out))


if __name__ == "__main__":
    main()
