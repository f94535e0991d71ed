"""Fusion of the branches' hypotheses into K output modes: a Set Transformer over the union of hypotheses.

    fusion = HypothesisFusion(num_branches=4, num_modes=5, feature_dim=1280, decoder="refine")
    traj, logits = fusion(hypotheses)  # N items: trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D]
    # -> traj [B, K, T, 2], logits [B, K]

Each element of the set is one hypothesis: its trajectory divided by ``traj_scale`` and its
branch-normalised log-probability, embedded to ``dim``, plus a learned embedding of the branch it came
from and (``use_feature``) a projection of that branch's pooled image feature. ``layers`` SAB blocks
(ISAB with ``inducing`` > 0) encode the set. The paper fixes only this much ("fuse all predicted
trajectories and their confidences by a Set Transformer reduced to the desired number of modes"); how the
K modes are read out is the ``decoder``:

- ``pma``: PMA with K learned seeds, one SAB over the modes, linear heads decode each mode's trajectory
  (x ``traj_scale``) and logit from its ``dim``-wide embedding. Every mode is decoded afresh.
- ``mixture``: the same K mode embeddings; each mode's trajectory is an attention-weighted mean of the
  hypotheses' trajectories (its own attention over the set) plus an offset decoded from the embedding
  (zero at initialisation, so a mode starts as a convex combination of hypotheses).
- ``select``: no trajectory is decoded; each hypothesis gets a fused score (its branch's log-probability
  plus a correction decoded from its encoded element, zero at initialisation) and the K best-scored
  hypotheses are the modes. In training mode the module returns all N x K_b hypotheses with their scores
  (trajectories [B, M, T, 2], logits [B, M]), so the fused MTP loss's classification term learns to rank
  the hypothesis closest to the ground truth first among all of them; in eval mode, the top K. The modes
  keep the branches' spread by construction, and at initialisation they are the union's top K. The
  eval-mode pick is the ``readout``: ``top`` (the K best scores), ``nms``, ``coverage`` or ``minade``
  (greedy, so that hypotheses several branches agree on do not take several modes;
  :func:`greedy_readout`).
- ``refine``: the K most probable hypotheses of the union (by their branch's own log-probability) seed
  the K modes: each seed's encoded element queries the whole set (MAB), the modes see each other (SAB),
  and each mode is its seed trajectory plus a decoded offset (zero at initialisation), with the seed's
  log-probability plus a decoded correction as its logit. At initialisation the fused output is the
  union's top K.

All three are invariant to the order of the hypotheses within a branch and depend on which branch each
came from. No torch.distributed here: the distributed runner calls this module on the fusion rank.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import nn

from fusion.set_transformer import ISAB, MAB, PMA, SAB

FUSION_DECODERS = ("pma", "mixture", "refine", "select")
FUSION_READOUTS = ("top", "nms", "coverage", "minade")  # eval mode: how K of M candidate modes are picked


class Hypotheses(Protocol):
    """One branch's output: trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D]."""

    trajectories: torch.Tensor
    logits: torch.Tensor
    feature: torch.Tensor


class HypothesisFusion(nn.Module):
    """Set Transformer over all branches' hypotheses -> K modes (see the module docstring).

    forward(hypotheses: N items with trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D])
    -> (trajectories [B, K, T, 2], logits [B, K]).
    """

    def __init__(self, num_branches: int, num_modes: int, feature_dim: int, dim: int = 128, heads: int = 4,
                 layers: int = 2, inducing: int = 0, use_feature: bool = True, layer_norm: bool = False,
                 horizon: int = 12, traj_scale: float = 10.0, decoder: str = "pma",
                 num_branch_modes: int = 0, readout: str = "top", radius: float = 2.0) -> None:
        super().__init__()
        if decoder not in FUSION_DECODERS:
            raise ValueError(f"fusion decoder {decoder!r} is not valid; choose one of "
                             f"{list(FUSION_DECODERS)}")
        if decoder in ("refine", "select") and 0 < num_branch_modes * num_branches < num_modes:
            raise ValueError(f"the {decoder} decoder takes {num_modes} modes from the {num_branches} x "
                             f"{num_branch_modes} hypotheses; give at least as many hypotheses as modes")
        self.num_branches = num_branches
        self.num_modes = num_modes
        self.horizon = horizon
        self.decoder_kind = decoder
        self.traj_scale = float(traj_scale)
        if readout not in FUSION_READOUTS or radius <= 0:
            raise ValueError(f"fusion readout {readout!r} / radius {radius}: choose a readout of "
                             f"{list(FUSION_READOUTS)} and a radius > 0 (metres)")
        self.readout, self.radius = readout, float(radius)
        self.embed = nn.Linear(horizon * 2 + 1, dim)
        self.branch_embedding = nn.Parameter(torch.zeros(num_branches, dim))
        nn.init.normal_(self.branch_embedding, std=0.02)
        self.feature_proj = nn.Linear(feature_dim, dim) if use_feature else None
        self.encoder = nn.Sequential(*(
            ISAB(dim, dim, heads, inducing, layer_norm) if inducing > 0 else SAB(dim, dim, heads, layer_norm)
            for _ in range(layers)))
        if decoder == "select":  # a score a hypothesis, nothing decoded: no unused parameters
            self.score_head = nn.Linear(dim, 1)
            nn.init.zeros_(self.score_head.weight)  # scores start as the branches' own log-probabilities
            nn.init.zeros_(self.score_head.bias)
            return
        if decoder == "refine":
            self.pool: nn.Module = MAB(dim, dim, dim, heads, layer_norm)
        else:
            self.pool = PMA(dim, num_modes, heads, layer_norm)
        self.decoder = SAB(dim, dim, heads, layer_norm)
        self.traj_head = nn.Linear(dim, horizon * 2)
        self.logit_head = nn.Linear(dim, 1)
        if decoder == "mixture":
            self.mix_q = nn.Linear(dim, dim)
            self.mix_k = nn.Linear(dim, dim)
        if decoder in ("mixture", "refine"):  # offsets start at zero: modes start from the hypotheses
            nn.init.zeros_(self.traj_head.weight)
            nn.init.zeros_(self.traj_head.bias)
        if decoder == "refine":  # logits start as the seeds' own log-probabilities
            nn.init.zeros_(self.logit_head.weight)
            nn.init.zeros_(self.logit_head.bias)

    def forward(self, hypotheses: Sequence[Hypotheses]) -> tuple[torch.Tensor, torch.Tensor]:
        if len(hypotheses) != self.num_branches:
            raise ValueError(f"fusion expects {self.num_branches} branch outputs, got {len(hypotheses)}")
        elements, trajs, logps = [], [], []
        for b, h in enumerate(hypotheses):
            bsz, kb = h.logits.shape
            flat = h.trajectories.reshape(bsz, kb, -1)  # [B, K_b, 2T]
            logp = torch.log_softmax(h.logits, dim=-1)  # [B, K_b]
            e = self.embed(torch.cat([flat / self.traj_scale, logp.unsqueeze(-1)], dim=-1))
            e = e + self.branch_embedding[b]
            if self.feature_proj is not None:
                e = e + self.feature_proj(h.feature).unsqueeze(1)
            elements.append(e)
            trajs.append(flat)
            logps.append(logp)
        enc = self.encoder(torch.cat(elements, dim=1))  # [B, M, dim], M = N * K_b
        traj_all = torch.cat(trajs, dim=1)  # [B, M, 2T]
        bsz = enc.shape[0]
        if self.decoder_kind == "select":
            scores = torch.cat(logps, dim=1) + self.score_head(enc).squeeze(-1)  # [B, M]
            if self.training:  # every hypothesis: the loss ranks the closest one first among all M
                return traj_all.reshape(bsz, -1, self.horizon, 2), scores
            return pick_modes(traj_all.reshape(bsz, -1, self.horizon, 2), scores, self.num_modes,
                              self.readout, self.radius)
        if self.decoder_kind == "refine":
            logp_all = torch.cat(logps, dim=1)  # [B, M]
            prior, top = logp_all.topk(self.num_modes, dim=1)  # [B, K], most probable first
            seeds = enc.gather(1, top.unsqueeze(-1).expand(-1, -1, enc.shape[-1]))
            z = self.decoder(self.pool(seeds, enc))  # [B, K, dim]
            base = traj_all.gather(1, top.unsqueeze(-1).expand(-1, -1, traj_all.shape[-1]))
            traj = base + self.traj_head(z) * self.traj_scale
            logits = prior + self.logit_head(z).squeeze(-1)
        else:
            z = self.decoder(self.pool(enc))  # [B, K, dim]
            traj = self.traj_head(z) * self.traj_scale
            if self.decoder_kind == "mixture":
                scores = self.mix_q(z) @ self.mix_k(enc).transpose(1, 2) / math.sqrt(enc.shape[-1])
                traj = traj + torch.softmax(scores, dim=-1) @ traj_all  # [B, K, 2T]
            logits = self.logit_head(z).squeeze(-1)
        return traj.reshape(bsz, self.num_modes, self.horizon, 2), logits


def pick_modes(traj: torch.Tensor, scores: torch.Tensor, k: int, readout: str = "top", radius: float = 2.0
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """K of M candidate modes by ``readout`` (``top``: the K best scores; else :func:`greedy_readout`).

    traj [B, M, T, 2], scores [B, M] -> (traj [B, K, T, 2], logits [B, K]), in pick order. The eval-mode
    readout of the ``select`` decoder, of MTP's modes and of CoverNet's most likely set members.
    """
    logits, idx = (scores.topk(k, dim=1) if readout == "top"
                   else greedy_readout(traj, scores, k, readout, radius))  # [B, K]
    return traj.gather(1, idx[:, :, None, None].expand(-1, -1, *traj.shape[2:])), logits


def greedy_readout(traj: torch.Tensor, scores: torch.Tensor, k: int, readout: str, radius: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """K of M hypotheses picked greedily (eval-mode readout of the ``select`` decoder).

    traj [B, M, T, 2], scores [B, M] -> (logits [B, K], indices [B, K]).

    - ``nms``: by score, skipping hypotheses whose mean pointwise distance to a pick is under ``radius``;
    - ``coverage``: the hypothesis that covers the most not yet covered probability mass, where
      ``softmax(scores)`` is the fused distribution over the M hypotheses and a pick covers every
      hypothesis within ``radius`` of it at every time step (the miss-rate criterion at 2 m): the
      greedy maximiser of the expected hit rate of the K picks under the model's own distribution
      (equal gains go to the more probable hypothesis);
    - ``minade``: the hypothesis that lowers most the expected minADE of the picks under the same
      distribution, ``sum_j softmax(scores)_j * min_(i picked) ADE(i, j)`` (hypothesis j standing for
      the ground truth): greedy weighted k-medoids, no radius; the first pick is the weighted medoid.

    When nothing left gains (nms: every hypothesis is near a pick), the best-scored unpicked ones fill
    the remaining places. The logits are the picks' own scores made non-increasing in pick order (a
    later pick keeps at most the score of the one before it, minus 1e-4 a place), so sorting by them
    reproduces the order.
    """
    bsz, m = scores.shape
    if k > m:
        raise ValueError(f"cannot pick {k} of {m} hypotheses")
    if readout not in ("nms", "coverage", "minade"):
        raise ValueError(f"unknown readout {readout!r}; choose nms, coverage or minade")
    diff = (traj.unsqueeze(2) - traj.unsqueeze(1)).norm(dim=-1)  # [B, M, M, T]
    ade = diff.mean(dim=-1)  # [B, M, M]
    near = (ade if readout == "nms" else diff.amax(dim=-1)) < radius  # [B, M, M]
    rows = torch.arange(bsz, device=scores.device)
    neg = torch.finfo(scores.dtype).min
    prob = torch.softmax(scores, dim=1)
    free = torch.ones(bsz, m, dtype=torch.bool, device=scores.device)  # nms: not near a pick
    uncovered = torch.ones(bsz, m, dtype=scores.dtype, device=scores.device)  # coverage: mass left
    nearest = torch.full((bsz, m), math.inf, dtype=scores.dtype, device=scores.device)  # minade: to a pick
    taken = torch.zeros(bsz, m, dtype=torch.bool, device=scores.device)
    picks = []
    for _ in range(k):
        fill = torch.where(taken, neg, scores).argmax(dim=1)  # the best-scored hypothesis not taken
        if readout == "nms":
            idx = torch.where(free.any(dim=1), torch.where(free, scores, neg).argmax(dim=1), fill)
        elif readout == "minade":  # expected min-ADE if candidate c were added: sum_j p_j min(m_j, ADE(c, j))
            cost = (torch.minimum(nearest.unsqueeze(1), ade) * prob.unsqueeze(1)).sum(dim=-1)  # [B, M]
            cost = torch.where(taken, torch.finfo(scores.dtype).max, cost - 1e-6 * prob)
            idx = cost.argmin(dim=1)
        else:
            gain = (near.to(scores.dtype) @ (prob * uncovered).unsqueeze(-1)).squeeze(-1)  # [B, M]
            gain = torch.where(taken, -1.0, gain + 1e-6 * prob)  # equal gains: the more probable
            best = gain.argmax(dim=1)
            idx = torch.where(gain[rows, best] > 1e-9, best, fill)
        picks.append(idx)
        taken[rows, idx] = True
        hit = near[rows, idx]  # [B, M]: hypotheses near the pick
        free = free & ~hit & ~taken
        uncovered = uncovered * (~hit).to(scores.dtype)
        nearest = torch.minimum(nearest, ade[rows, idx])
    top = torch.stack(picks, dim=1)  # [B, K]
    own = scores.gather(1, top)
    step = 1e-4 * torch.arange(k, device=scores.device, dtype=scores.dtype)
    logits = torch.cummin(own + step, dim=1).values - step  # non-increasing, = own where already so
    return logits, top
