"""Multi-mode trajectory losses, vectorised over the batch (options and rationale: docs/model.md, Losses).

- ``mtp_loss(trajectories [B, K, T, 2], logits [B, K], target [B, T, 2], ...) -> (loss, best_mode [B])``:
  the nuScenes devkit's ``MTPLoss`` without its per-sample loop. Best mode: among the modes whose end point
  is within ``angle_threshold_deg`` of the ground truth's end-point direction, the lowest mean L2 (ties:
  lower index; zero and NaN end points as the devkit). None qualifying: ``fallback="closest"`` (default,
  deterministic: the lowest mean L2 of all) or ``"random"`` (the devkit's, torch RNG). Loss = cross
  entropy + ``regression_weight`` x ``regression`` (``smooth_l1`` as the devkit, ``l2``, ``mse``) of the
  best mode, batch mean: equal to the devkit's wherever the devkit makes no random choice.
- ``angle_scaling``: each sample's loss times a weight growing with the ground-truth steering angle
  (the paper): ``"described"`` ``min(exp(|atan2(x_T, y_T)| / T), max_weight)`` in degrees (weight 1 for
  end points within ``angle_min_displacement`` of the start), ``"literal"`` the printed
  ``exp(tanh(y_T / x_T) / 20)``, ``"none"`` (default) weight 1.
- ``total_loss``: the fused modes' MTP loss + ``aux_weight`` x each branch's own (``aux_classification``
  false: their regression terms only); ``fused_target`` is the fused term's classification target:
  ``"best"`` (the best mode), ``"hit"`` (the highest-scored mode within ``hit_radius`` of the ground truth
  at every step, else the best) or ``"soft"`` (``softmax(-ADE / soft_temperature)`` over the modes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch.nn import functional as F

REGRESSIONS = ("smooth_l1", "l2", "mse")
FALLBACKS = ("closest", "random")
FUSED_TARGETS = ("best", "hit", "soft")
ANGLE_SCALINGS = ("none", "described", "literal")
_EPS_DEVKIT = 1e-5


@dataclass
class LossConfig:
    """Loss settings (the ``[loss]`` table of a run config)."""

    regression: str = "smooth_l1"  # smooth_l1 (devkit) | l2 (paper formula) | mse
    regression_weight: float = 1.0
    angle_threshold_deg: float = 5.0  # best-mode rule, as the devkit
    fallback: str = "closest"  # closest (deterministic, default) | random (devkit)
    angle_scaling: str = "none"  # none | described | literal
    angle_temperature_deg: float = 20.0
    angle_max_weight: float = 90.0
    angle_min_displacement: float = 1.0
    aux_weight: float = 0.0  # weight of the mean per-branch MTP loss; 0 disables it
    aux_classification: bool = True  # false: the per-branch losses keep only their regression term
    fused_target: str = "best"  # classification target of the fused term: best (devkit) | hit | soft
    hit_radius: float = 2.0  # metres, every point: a mode within it "hits" (fused_target = "hit")
    soft_temperature: float = 1.0  # metres of ADE per e-fold of the target (fused_target = "soft")

    def validate(self) -> None:
        for name, value, allowed in (("regression", self.regression, REGRESSIONS),
                                     ("fallback", self.fallback, FALLBACKS),
                                     ("angle_scaling", self.angle_scaling, ANGLE_SCALINGS),
                                     ("fused_target", self.fused_target, FUSED_TARGETS)):
            if value not in allowed:
                raise ValueError(f"loss.{name}={value!r} is not valid; choose one of {list(allowed)}")
        if self.angle_temperature_deg <= 0:
            raise ValueError("loss.angle_temperature_deg must be > 0")
        if self.aux_weight < 0 or self.regression_weight < 0:
            raise ValueError("loss.aux_weight and loss.regression_weight must be >= 0")
        if not self.hit_radius > 0:
            raise ValueError(f"loss.hit_radius={self.hit_radius} must be > 0 (metres)")
        if not self.soft_temperature > 0:
            raise ValueError(f"loss.soft_temperature={self.soft_temperature} must be > 0 (metres)")


class _Hypothesis(Protocol):
    trajectories: torch.Tensor
    logits: torch.Tensor


def end_point_angles(trajectories: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between each mode's final point and the ground truth's final point, as the devkit.

    trajectories [B, K, T, 2], target [B, T, 2] -> [B, K] float64 in [0, 180).
    """
    last_p = trajectories[:, :, -1, :]
    last_t = target[:, -1, :].unsqueeze(1)
    prod = torch.linalg.vector_norm(last_t, dim=-1) * torch.linalg.vector_norm(last_p, dim=-1)
    dot = (last_t * last_p).sum(-1)
    cos = (dot.double() / prod.double()).clamp(-1.0, 1.0)
    angle = torch.rad2deg(torch.acos(cos))
    angle = torch.where(prod == 0, torch.zeros_like(angle), angle)
    angle = torch.where(angle >= 180.0, angle - _EPS_DEVKIT, angle)
    nan = torch.isnan(last_p).any(-1) | torch.isnan(last_t).any(-1)
    return torch.where(nan, torch.full_like(angle, 180.0 - _EPS_DEVKIT), angle)


@torch.no_grad()
def best_modes(trajectories: torch.Tensor, target: torch.Tensor, angle_threshold_deg: float = 5.0,
               fallback: str = "closest", generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """The devkit's best-mode rule, vectorised.

    trajectories [B, K, T, 2], target [B, T, 2] -> (best [B] int64, qualified [B] bool: some mode was within
    the angle threshold, i.e. the choice is not a fallback).
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"fallback={fallback!r} is not valid; choose one of {list(FALLBACKS)}")
    angles = end_point_angles(trajectories, target)
    ade = torch.linalg.vector_norm(target.unsqueeze(1) - trajectories, dim=-1).mean(-1)
    ok = angles <= angle_threshold_deg
    best = torch.where(ok, ade, torch.full_like(ade, math.inf)).argmin(dim=1)
    qualified = ok.any(dim=1)
    if fallback == "closest":
        other = ade.argmin(dim=1)
    else:
        other = torch.randint(0, trajectories.shape[1], best.shape, generator=generator, device=best.device)
    return torch.where(qualified, best, other), qualified


def angle_weights(target: torch.Tensor, mode: str = "described", temperature_deg: float = 20.0,
                  max_weight: float = 90.0, min_displacement: float = 1.0) -> torch.Tensor:
    """Per-sample angle-scaled-loss weight (see the module docstring). target [B, T, 2] -> [B]."""
    end = target[:, -1, :]
    x, y = end[:, 0], end[:, 1]
    if mode == "none":
        return torch.ones_like(x)
    if mode == "described":
        alpha = torch.rad2deg(torch.atan2(x, y)).abs()
        w = torch.exp(alpha / temperature_deg).clamp(max=max_weight)
        moving = torch.linalg.vector_norm(end, dim=-1) >= min_displacement
        return torch.where(moving, w, torch.ones_like(w))
    if mode == "literal":
        w = torch.exp(torch.tanh(y / x) / 20.0)
        return torch.where(torch.isnan(w), torch.ones_like(w), w)
    raise ValueError(f"angle_scaling={mode!r} is not valid; choose one of {list(ANGLE_SCALINGS)}")


@torch.no_grad()
def hit_targets(trajectories: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, best: torch.Tensor,
                radius: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Classification target ``fused_target="hit"``: the highest-logit mode among those that hit.

    A mode hits when every one of its points is within ``radius`` metres of the ground truth (the devkit's
    miss criterion). trajectories [B, K, T, 2], logits [B, K], target [B, T, 2], best [B] (the fallback:
    the best mode) -> (targets [B] int64, hit [B] bool: some mode hit).
    """
    dist = torch.linalg.vector_norm(trajectories - target.unsqueeze(1), dim=-1).amax(dim=-1)  # [B, K]
    hits = dist < radius
    scored = torch.where(hits, logits, torch.full_like(logits, -math.inf))
    hit = hits.any(dim=1)
    return torch.where(hit, scored.argmax(dim=1), best), hit


@torch.no_grad()
def soft_targets(trajectories: torch.Tensor, target: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
    """Classification target ``fused_target="soft"``: ``softmax(-ADE / temperature)`` over the modes.

    trajectories [B, K, T, 2], target [B, T, 2] -> probabilities [B, K] (rows sum to 1; ADE in metres).
    """
    ade = torch.linalg.vector_norm(trajectories - target.unsqueeze(1), dim=-1).mean(dim=-1)  # [B, K]
    return torch.softmax(-ade / temperature, dim=1)


def _regression(best_traj: torch.Tensor, target: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "smooth_l1":
        return F.smooth_l1_loss(best_traj, target, reduction="none").mean(dim=(1, 2))
    if kind == "l2":
        return torch.linalg.vector_norm(best_traj - target, dim=-1).mean(dim=1)
    if kind == "mse":
        return (best_traj - target).pow(2).mean(dim=(1, 2))
    raise ValueError(f"regression={kind!r} is not valid; choose one of {list(REGRESSIONS)}")


def mtp_loss_terms(trajectories: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, *,
                   regression: str = "smooth_l1", regression_weight: float = 1.0,
                   angle_threshold_deg: float = 5.0, fallback: str = "closest", angle_scaling: str = "none",
                   angle_temperature_deg: float = 20.0, angle_max_weight: float = 90.0,
                   angle_min_displacement: float = 1.0, generator: torch.Generator | None = None,
                   class_target: str = "best", hit_radius: float = 2.0,
                   soft_temperature: float = 1.0) -> dict[str, torch.Tensor]:
    """Per-sample terms of the MTP loss.

    trajectories [B, K, T, 2], logits [B, K], target [B, T, 2] -> dict of [B] tensors ``loss`` (weighted
    total), ``classification``, ``regression``, ``weight``, ``best_mode`` and ``class_target`` (int64; the
    best mode unless ``class_target="hit"``, see :func:`hit_targets`; with ``"soft"`` the probabilities
    [B, K] of :func:`soft_targets`).
    """
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories must be [B, K, T, 2], got {tuple(trajectories.shape)}")
    if logits.shape != trajectories.shape[:2]:
        raise ValueError(f"logits must be [B, K] = {tuple(trajectories.shape[:2])}, "
                         f"got {tuple(logits.shape)}")
    if target.ndim == 4 and target.shape[1] == 1:  # the devkit's [B, 1, T, 2] layout
        target = target[:, 0]
    if target.shape != (trajectories.shape[0], *trajectories.shape[2:]):
        raise ValueError(f"target must be [B, T, 2] = {(trajectories.shape[0], *trajectories.shape[2:])}, "
                         f"got {tuple(target.shape)}")
    best, _ = best_modes(trajectories.detach(), target, angle_threshold_deg, fallback, generator)
    best_traj = trajectories[torch.arange(trajectories.shape[0], device=best.device), best]
    if class_target == "hit":
        cls_target = hit_targets(trajectories.detach(), logits.detach(), target, best, hit_radius)[0]
    elif class_target == "soft":
        cls_target = soft_targets(trajectories.detach(), target, soft_temperature).to(logits.dtype)
    elif class_target == "best":
        cls_target = best
    else:
        raise ValueError(f"class_target={class_target!r} is not valid; choose one of {list(FUSED_TARGETS)}")
    cls = F.cross_entropy(logits, cls_target, reduction="none")
    reg = _regression(best_traj, target, regression)
    weight = angle_weights(target, angle_scaling, angle_temperature_deg, angle_max_weight,
                           angle_min_displacement).to(cls.dtype)
    return {"loss": weight * (cls + regression_weight * reg), "classification": cls, "regression": reg,
            "weight": weight, "best_mode": best, "class_target": cls_target}


def mtp_loss(trajectories: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, *,
             regression: str = "smooth_l1", regression_weight: float = 1.0, angle_threshold_deg: float = 5.0,
             fallback: str = "closest", angle_scaling: str = "none", angle_temperature_deg: float = 20.0,
             angle_max_weight: float = 90.0, angle_min_displacement: float = 1.0,
             generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch-mean MTP loss. trajectories [B, K, T, 2], logits [B, K], target [B, T, 2] (or [B, 1, T, 2]).

    Returns (scalar loss, best_mode [B] int64). Defaults equal the devkit's ``MTPLoss`` (see module doc).
    """
    t = mtp_loss_terms(trajectories, logits, target, regression=regression,
                       regression_weight=regression_weight, angle_threshold_deg=angle_threshold_deg,
                       fallback=fallback, angle_scaling=angle_scaling,
                       angle_temperature_deg=angle_temperature_deg, angle_max_weight=angle_max_weight,
                       angle_min_displacement=angle_min_displacement, generator=generator)
    return t["loss"].mean(), t["best_mode"]


def _cfg_kwargs(cfg: LossConfig) -> dict:
    return {"regression": cfg.regression, "regression_weight": cfg.regression_weight,
            "angle_threshold_deg": cfg.angle_threshold_deg, "fallback": cfg.fallback,
            "angle_scaling": cfg.angle_scaling, "angle_temperature_deg": cfg.angle_temperature_deg,
            "angle_max_weight": cfg.angle_max_weight, "angle_min_displacement": cfg.angle_min_displacement}


def total_loss(fused: tuple[torch.Tensor, torch.Tensor], hypotheses: Sequence[_Hypothesis] | None,
               target: torch.Tensor, cfg: LossConfig) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Training loss of a multi-mode model.

    fused: (trajectories [B, K, T, 2], logits [B, K]) - the model's output; hypotheses: each branch's
    ``BranchOutput`` (trajectories [B, K_b, T, 2], logits [B, K_b]) or None; target [B, T, 2].
    loss = MTP(fused) + aux_weight * mean_b MTP(branch b); the fused term's classification target is
    ``cfg.fused_target`` (the branches' terms always use the best mode). With ``aux_classification``
    false a branch's term is its regression term only (as weighted in the MTP loss): the branch's own
    best hypothesis is still pulled to the ground truth, but its logits are trained only through the
    fused term (the ``select`` fusion scores each hypothesis by its branch's log-probability plus a
    correction, so the fused cross entropy reaches them), not toward its own closest hypothesis.
    Returns (scalar loss, terms) where terms holds detached scalars ``loss``, ``fused``, ``fused_cls``,
    ``fused_reg`` and, with auxiliary losses, ``aux`` and ``branch_{i}``.
    """
    kw = _cfg_kwargs(cfg)
    t = mtp_loss_terms(fused[0], fused[1], target, **kw, class_target=cfg.fused_target,
                       hit_radius=cfg.hit_radius, soft_temperature=cfg.soft_temperature)
    fused_loss = t["loss"].mean()
    terms = {"fused": fused_loss.detach(), "fused_cls": t["classification"].mean().detach(),
             "fused_reg": t["regression"].mean().detach()}
    loss = fused_loss
    if cfg.aux_weight > 0 and hypotheses:
        branch_losses = []
        for h in hypotheses:
            bt = mtp_loss_terms(h.trajectories, h.logits, target, **kw)
            branch_losses.append((bt["loss"] if cfg.aux_classification
                                  else bt["weight"] * cfg.regression_weight * bt["regression"]).mean())
        for i, bl in enumerate(branch_losses):
            terms[f"branch_{i}"] = bl.detach()
        aux = torch.stack(branch_losses).mean()
        terms["aux"] = aux.detach()
        loss = loss + cfg.aux_weight * aux
    terms["loss"] = loss.detach()
    return loss, terms
