"""Vectorised nuScenes prediction metrics: minADE_k, minFDE_k, MissRate_k over a whole batch at once.

Same definitions as the devkit's metric classes (``nuscenes.eval.prediction.metrics``): modes are ranked
by probability (descending, the devkit's ``argsort`` order, so ties break the same way); minADE_k /
minFDE_k are the minimum mean / final L2 error over the k most likely modes; a sample is a miss at k when
every one of its k most likely modes has some point at least ``miss_tolerance`` metres from the ground
truth (devkit ``MissRateTopK``, tolerance 2 m); k larger than the number of modes means all modes. Values
are the means over the batch (the devkit's ``RowMean``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


def _np(x: np.ndarray | torch.Tensor, dtype: type | None = np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def per_sample_metrics(
    traj: np.ndarray | torch.Tensor,
    probs: np.ndarray | torch.Tensor,
    target: np.ndarray | torch.Tensor,
    ks: Sequence[int] = (1, 5, 10),
    miss_tolerance: float = 2.0,
) -> dict[str, np.ndarray]:
    """Per-sample values. traj [B, K, T, 2], probs [B, K] (probabilities or logits: only the order
    matters), target [B, T, 2] -> dict of [B] float64 arrays ``minADE_k``, ``minFDE_k``, ``MissRate_k``."""
    traj, target = _np(traj), _np(target)
    p = _np(probs, None)  # keep the dtype: the sort order of ties must be the devkit's
    if traj.ndim != 4 or traj.shape[-1] != 2:
        raise ValueError(f"traj must be [B, K, T, 2], got {traj.shape}")
    b, k = traj.shape[:2]
    if p.shape != (b, k):
        raise ValueError(f"probs must be [B, K] = {(b, k)}, got {p.shape}")
    if target.shape != (b, *traj.shape[2:]):
        raise ValueError(f"target must be [B, T, 2] = {(b, *traj.shape[2:])}, got {target.shape}")
    dist = np.linalg.norm(traj - target[:, None], axis=-1)  # [B, K, T]
    order = np.flip(p.argsort(axis=-1), axis=-1)
    rows = np.arange(b)[:, None]
    ade = np.minimum.accumulate(dist.mean(-1)[rows, order], axis=-1)
    fde = np.minimum.accumulate(dist[..., -1][rows, order], axis=-1)
    miss = np.minimum.accumulate((dist.max(-1) >= miss_tolerance)[rows, order].astype(np.float64), axis=-1)
    out: dict[str, np.ndarray] = {}
    for name, arr in (("minADE", ade), ("minFDE", fde), ("MissRate", miss)):
        for kk in ks:
            out[f"{name}_{kk}"] = arr[:, min(kk, k) - 1]
    return out


def prediction_metrics(
    traj: np.ndarray | torch.Tensor,
    probs: np.ndarray | torch.Tensor,
    target: np.ndarray | torch.Tensor,
    ks: Sequence[int] = (1, 5, 10),
    miss_tolerance: float = 2.0,
) -> dict[str, float]:
    """Batch means. traj [B, K, 12, 2], probs [B, K], target [B, 12, 2] ->
    {minADE_1, minADE_5, minADE_10, minFDE_1, ..., MissRate_10} (for ``ks`` = (1, 5, 10))."""
    return {
        name: float(v.mean())
        for name, v in per_sample_metrics(traj, probs, target, ks, miss_tolerance).items()
    }
