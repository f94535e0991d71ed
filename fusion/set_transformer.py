"""Set Transformer blocks (Lee et al., 2019): MAB, SAB, ISAB and PMA.

All blocks take sets as tensors ``[B, n, dim]`` and are permutation-equivariant (MAB, SAB, ISAB) or
permutation-invariant (PMA) in the set dimension ``n``. Written from the paper's equations:

    MAB(X, Y) = H + rFF(H),   H = X W_q + softmax((X W_q)(Y W_k)^T / sqrt(d)) (Y W_v)   (per head)
    SAB(X) = MAB(X, X)
    ISAB(X) = MAB(X, MAB(I, X))      with m learned inducing points I
    PMA_k(X) = MAB(S, X)             with k learned seed vectors S

LayerNorm after each residual is optional (off by default, as in the reference implementation).
No dropout and no masking: the sets ParallelNet fuses always have a fixed size.
"""

from __future__ import annotations

import math

import torch
from torch import nn


class MAB(nn.Module):
    """Multihead attention block: queries from ``x`` [B, n, dim_q], keys/values from ``y`` [B, m, dim_k].

    Returns ``[B, n, dim]``.
    """

    def __init__(self, dim_q: int, dim_k: int, dim: int, num_heads: int = 4,
                 layer_norm: bool = False) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"MAB width {dim} must be divisible by num_heads={num_heads}; "
                             "choose fusion_dim as a multiple of fusion_heads")
        self.dim = dim
        self.num_heads = num_heads
        self.fc_q = nn.Linear(dim_q, dim)
        self.fc_k = nn.Linear(dim_k, dim)
        self.fc_v = nn.Linear(dim_k, dim)
        self.fc_o = nn.Linear(dim, dim)
        self.ln0 = nn.LayerNorm(dim) if layer_norm else nn.Identity()
        self.ln1 = nn.LayerNorm(dim) if layer_norm else nn.Identity()

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        q = self.fc_q(x)
        k = self.fc_k(y)
        v = self.fc_v(y)
        b, n, _ = q.shape
        m = k.shape[1]
        h = self.num_heads
        dh = self.dim // h
        qh = q.view(b, n, h, dh).transpose(1, 2)  # [B, h, n, dh]
        kh = k.view(b, m, h, dh).transpose(1, 2)
        vh = v.view(b, m, h, dh).transpose(1, 2)
        # As in the paper, scores are scaled by sqrt(dim) (the full width), not sqrt(dim / heads).
        attn = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(self.dim), dim=-1)
        out = q + (attn @ vh).transpose(1, 2).reshape(b, n, self.dim)
        out = self.ln0(out)
        out = out + torch.relu(self.fc_o(out))
        return self.ln1(out)


class SAB(nn.Module):
    """Set attention block ``MAB(X, X)``: [B, n, dim_in] -> [B, n, dim]."""

    def __init__(self, dim_in: int, dim: int, num_heads: int = 4, layer_norm: bool = False) -> None:
        super().__init__()
        self.mab = MAB(dim_in, dim_in, dim, num_heads, layer_norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mab(x, x)


class ISAB(nn.Module):
    """Induced set attention block with ``num_inducing`` learned points: [B, n, dim_in] -> [B, n, dim].

    Cost is O(n * m) instead of O(n^2).
    """

    def __init__(self, dim_in: int, dim: int, num_heads: int = 4, num_inducing: int = 16,
                 layer_norm: bool = False) -> None:
        super().__init__()
        self.inducing = nn.Parameter(torch.empty(1, num_inducing, dim))
        nn.init.xavier_uniform_(self.inducing)
        self.mab0 = MAB(dim, dim_in, dim, num_heads, layer_norm)
        self.mab1 = MAB(dim_in, dim, dim, num_heads, layer_norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.mab0(self.inducing.expand(x.shape[0], -1, -1), x)
        return self.mab1(x, h)


class PMA(nn.Module):
    """Pooling by multihead attention with ``num_seeds`` learned seeds: [B, n, dim] -> [B, num_seeds, dim].

    The output size does not depend on ``n``; the output is invariant to permutations of the input set.
    """

    def __init__(self, dim: int, num_seeds: int, num_heads: int = 4, layer_norm: bool = False) -> None:
        super().__init__()
        self.seeds = nn.Parameter(torch.empty(1, num_seeds, dim))
        nn.init.xavier_uniform_(self.seeds)
        self.mab = MAB(dim, dim, dim, num_heads, layer_norm)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mab(self.seeds.expand(x.shape[0], -1, -1), x)
