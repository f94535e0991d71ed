"""Fusion of the branches' hypotheses into K output modes: a Set Transformer over the union of hypotheses.

    fusion = HypothesisFusion(num_branches=4, num_modes=5, feature_dim=1280, decoder="refine")
    traj, logits = fusion(hypotheses)  # N items: trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D]
    # -> traj [B, K, T, 2], logits [B, K]

Each element of the set is one hypothesis (its trajectory / ``traj_scale`` and its branch-normalised
log-probability), embedded to ``dim``, plus a learned embedding of its branch and (``use_feature``) a
projection of that branch's pooled image feature; ``layers`` SAB blocks (ISAB with ``inducing`` > 0)
encode the set (``HypothesisFusion.encode``). How the K modes are read out is the decoder, one subclass
each, chosen once by name: ``HypothesisFusion(..., decoder="refine")`` is a ``RefineFusion``
(``FUSION_DECODERS``: ``pma``, ``mixture``, ``refine``, ``select``). A decoder's parameters sit beside the
encoder's, so the state_dict keys are those of the one-class module this replaced. Every decoder is
invariant to the order of the hypotheses within a branch and depends on which branch each came from.
``pick_modes``/``greedy_readout``: the eval-mode readouts (``top``, ``nms``, ``coverage``, ``minade``).
Why each decoder exists and what it scored: docs/model.md. No torch.distributed here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar, Protocol

import torch
from torch import nn

from fusion.set_transformer import ISAB, MAB, PMA, SAB

FUSION_READOUTS = ("top", "nms", "coverage", "minade")  # eval mode: how K of M candidate modes are picked


class Hypotheses(Protocol):
    """One branch's output: trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D]."""

    trajectories: torch.Tensor
    logits: torch.Tensor
    feature: torch.Tensor


class HypothesisFusion(nn.Module):
    """Set Transformer over all branches' hypotheses -> K modes; the decoder subclass named by ``decoder``.

    forward(hypotheses: N items with trajectories [B, K_b, T, 2], logits [B, K_b], feature [B, D])
    -> (trajectories [B, K, T, 2], logits [B, K]). ``ValueError`` for an unknown decoder or readout, a
    radius <= 0, or a decoder that takes its modes from fewer than K hypotheses.
    """

    decoders: ClassVar[dict[str, type[HypothesisFusion]]] = {}
    name: ClassVar[str] = ""
    takes_hypotheses: ClassVar[bool] = False  # the modes are K of the N x K_b hypotheses

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        HypothesisFusion.decoders[cls.name] = cls

    def __new__(cls, *args: Any, decoder: str = "pma", **kwargs: Any) -> HypothesisFusion:
        if cls is HypothesisFusion:  # chosen once, by name
            if decoder not in cls.decoders:
                raise ValueError(f"fusion decoder {decoder!r} is not valid; choose one of "
                                 f"{list(cls.decoders)}")
            cls = cls.decoders[decoder]
        return super().__new__(cls)

    def __init__(self, num_branches: int, num_modes: int, feature_dim: int, dim: int = 128, heads: int = 4,
                 layers: int = 2, inducing: int = 0, use_feature: bool = True, layer_norm: bool = False, *,
                 horizon: int = 12, traj_scale: float = 10.0, decoder: str = "pma",
                 num_branch_modes: int = 0, readout: str = "top", radius: float = 2.0) -> None:
        super().__init__()
        if self.takes_hypotheses and 0 < num_branch_modes * num_branches < num_modes:
            raise ValueError(f"the {self.name} decoder takes {num_modes} modes from the {num_branches} x "
                             f"{num_branch_modes} hypotheses; give at least as many hypotheses as modes")
        self.num_branches = num_branches
        self.num_modes = num_modes
        self.horizon = horizon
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
        self.build_decoder(dim, heads, layer_norm)

    @property
    def decoder_kind(self) -> str:
        return self.name

    def build_decoder(self, dim: int, heads: int, layer_norm: bool) -> None:
        """Create the decoder's parameters (after the encoder's: the same initialisation draws)."""
        raise NotImplementedError

    def decode(self, enc: torch.Tensor, traj_all: torch.Tensor, logp_all: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """enc [B, M, dim], traj_all [B, M, 2T], logp_all [B, M] -> (traj [B, K', T, 2], logits [B, K'])."""
        raise NotImplementedError

    def encode(self, hypotheses: Sequence[Hypotheses]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """-> (encoded set [B, M, dim], trajectories [B, M, 2T], branch log-probabilities [B, M]),
        M = N * K_b, branch by branch."""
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
        return self.encoder(torch.cat(elements, dim=1)), torch.cat(trajs, dim=1), torch.cat(logps, dim=1)

    def forward(self, hypotheses: Sequence[Hypotheses]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.decode(*self.encode(hypotheses))

    def _mode_heads(self, dim: int, heads: int, layer_norm: bool, pool: nn.Module) -> None:
        """``pool`` to K mode embeddings, one SAB over the modes, trajectory and logit heads."""
        self.pool = pool
        self.decoder = SAB(dim, dim, heads, layer_norm)
        self.traj_head = nn.Linear(dim, self.horizon * 2)
        self.logit_head = nn.Linear(dim, 1)


def _zero(layer: nn.Linear) -> None:
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)


class PMAFusion(HypothesisFusion):
    """``pma``: PMA with K learned seeds, one SAB over the modes; linear heads decode each mode's
    trajectory (x ``traj_scale``) and logit from its ``dim``-wide embedding: every mode decoded afresh."""

    name = "pma"

    def build_decoder(self, dim: int, heads: int, layer_norm: bool) -> None:
        self._mode_heads(dim, heads, layer_norm, PMA(dim, self.num_modes, heads, layer_norm))

    def decode(self, enc: torch.Tensor, traj_all: torch.Tensor, logp_all: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.decoder(self.pool(enc))  # [B, K, dim]
        traj = self.traj_head(z) * self.traj_scale
        return traj.reshape(enc.shape[0], self.num_modes, self.horizon, 2), self.logit_head(z).squeeze(-1)


class MixtureFusion(HypothesisFusion):
    """``mixture``: the K mode embeddings of ``pma``; each mode's trajectory is an attention-weighted mean
    of the hypotheses' trajectories (its own attention over the set) plus an offset decoded from the
    embedding (zero at initialisation: a mode starts as a convex combination of hypotheses)."""

    name = "mixture"

    def build_decoder(self, dim: int, heads: int, layer_norm: bool) -> None:
        self._mode_heads(dim, heads, layer_norm, PMA(dim, self.num_modes, heads, layer_norm))
        self.mix_q = nn.Linear(dim, dim)
        self.mix_k = nn.Linear(dim, dim)
        _zero(self.traj_head)

    def decode(self, enc: torch.Tensor, traj_all: torch.Tensor, logp_all: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.decoder(self.pool(enc))  # [B, K, dim]
        scores = self.mix_q(z) @ self.mix_k(enc).transpose(1, 2) / math.sqrt(enc.shape[-1])
        traj = self.traj_head(z) * self.traj_scale + torch.softmax(scores, dim=-1) @ traj_all  # [B, K, 2T]
        return traj.reshape(enc.shape[0], self.num_modes, self.horizon, 2), self.logit_head(z).squeeze(-1)


class RefineFusion(HypothesisFusion):
    """``refine``: the K most probable hypotheses of the union (by their branch's own log-probability)
    seed the modes: each seed's encoded element queries the whole set (MAB), the modes see each other
    (SAB); a mode is its seed trajectory plus a decoded offset, its logit the seed's log-probability plus
    a decoded correction (both zero at initialisation: the fused output starts as the union's top K)."""

    name = "refine"
    takes_hypotheses = True

    def build_decoder(self, dim: int, heads: int, layer_norm: bool) -> None:
        self._mode_heads(dim, heads, layer_norm, MAB(dim, dim, dim, heads, layer_norm))
        _zero(self.traj_head)
        _zero(self.logit_head)

    def decode(self, enc: torch.Tensor, traj_all: torch.Tensor, logp_all: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        prior, top = logp_all.topk(self.num_modes, dim=1)  # [B, K], most probable first
        seeds = enc.gather(1, top.unsqueeze(-1).expand(-1, -1, enc.shape[-1]))
        z = self.decoder(self.pool(seeds, enc))  # [B, K, dim]
        base = traj_all.gather(1, top.unsqueeze(-1).expand(-1, -1, traj_all.shape[-1]))
        traj = base + self.traj_head(z) * self.traj_scale
        logits = prior + self.logit_head(z).squeeze(-1)
        return traj.reshape(enc.shape[0], self.num_modes, self.horizon, 2), logits


class SelectFusion(HypothesisFusion):
    """``select``: nothing decoded; each hypothesis gets a fused score (its branch's log-probability plus a
    correction decoded from its encoded element, zero at initialisation). Training mode returns all
    M = N x K_b hypotheses with their scores (trajectories [B, M, T, 2], logits [B, M]), so the fused MTP
    loss ranks the closest one first among all of them; eval mode the K picked by ``readout``
    (``pick_modes``)."""

    name = "select"
    takes_hypotheses = True

    def build_decoder(self, dim: int, heads: int, layer_norm: bool) -> None:
        self.score_head = nn.Linear(dim, 1)  # a score a hypothesis, nothing decoded: no unused parameters
        _zero(self.score_head)  # scores start as the branches' own log-probabilities

    def decode(self, enc: torch.Tensor, traj_all: torch.Tensor, logp_all: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        scores = logp_all + self.score_head(enc).squeeze(-1)  # [B, M]
        traj = traj_all.reshape(enc.shape[0], -1, self.horizon, 2)
        if self.training:
            return traj, scores
        return pick_modes(traj, scores, self.num_modes, self.readout, self.radius)


FUSION_DECODERS = tuple(HypothesisFusion.decoders)  # ("pma", "mixture", "refine", "select")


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
    reproduces the order. ``ValueError`` for ``k > M`` or an unknown readout.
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
    state = _GreedyState(scores, ade, near)
    picks = []
    for _ in range(k):
        idx = state.next_pick(readout)
        picks.append(idx)
        state.take(idx, rows)
    top = torch.stack(picks, dim=1)  # [B, K]
    own = scores.gather(1, top)
    step = 1e-4 * torch.arange(k, device=scores.device, dtype=scores.dtype)
    logits = torch.cummin(own + step, dim=1).values - step  # non-increasing, = own where already so
    return logits, top


class _GreedyState:
    """What ``greedy_readout`` knows after each pick, for the three readouts at once."""

    def __init__(self, scores: torch.Tensor, ade: torch.Tensor, near: torch.Tensor) -> None:
        bsz, m = scores.shape
        opts = {"dtype": scores.dtype, "device": scores.device}
        self.scores, self.ade, self.near = scores, ade, near
        self.prob = torch.softmax(scores, dim=1)
        self.free = torch.ones(bsz, m, dtype=torch.bool, device=scores.device)  # nms: not near a pick
        self.uncovered = torch.ones(bsz, m, **opts)  # coverage: mass left
        self.nearest = torch.full((bsz, m), math.inf, **opts)  # minade: ADE to the nearest pick
        self.taken = torch.zeros(bsz, m, dtype=torch.bool, device=scores.device)

    def next_pick(self, readout: str) -> torch.Tensor:
        """[B] the next hypothesis to pick."""
        scores, prob, taken = self.scores, self.prob, self.taken
        neg = torch.finfo(scores.dtype).min
        fill = torch.where(taken, neg, scores).argmax(dim=1)  # the best-scored hypothesis not taken
        if readout == "nms":
            return torch.where(self.free.any(dim=1), torch.where(self.free, scores, neg).argmax(dim=1), fill)
        if readout == "minade":  # expected min-ADE if candidate c were added: sum_j p_j min(m_j, ADE(c, j))
            cost = (torch.minimum(self.nearest.unsqueeze(1), self.ade) * prob.unsqueeze(1)).sum(dim=-1)
            cost = torch.where(taken, torch.finfo(scores.dtype).max, cost - 1e-6 * prob)  # [B, M]
            return cost.argmin(dim=1)
        gain = (self.near.to(scores.dtype) @ (prob * self.uncovered).unsqueeze(-1)).squeeze(-1)  # [B, M]
        gain = torch.where(taken, -1.0, gain + 1e-6 * prob)  # equal gains: the more probable
        best = gain.argmax(dim=1)
        rows = torch.arange(len(scores), device=scores.device)
        return torch.where(gain[rows, best] > 1e-9, best, fill)

    def take(self, idx: torch.Tensor, rows: torch.Tensor) -> None:
        self.taken[rows, idx] = True
        hit = self.near[rows, idx]  # [B, M]: hypotheses near the pick
        self.free = self.free & ~hit & ~self.taken
        self.uncovered = self.uncovered * (~hit).to(self.scores.dtype)
        self.nearest = torch.minimum(self.nearest, self.ade[rows, idx])
