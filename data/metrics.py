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


def mode_spread(traj: np.ndarray | torch.Tensor, probs: np.ndarray | torch.Tensor, k: int = 5) -> float:
    """Mode diversity: the mean pairwise distance (m) between the end points of the ``k`` most likely modes,
    averaged over the batch. traj [B, K, T, 2], probs [B, K] (probabilities or logits). 0 for one mode;
    a collapsed prediction (all modes alike) is near 0 whatever its accuracy."""
    traj, p = _np(traj), _np(probs, None)
    b, kk = traj.shape[:2]
    k = min(k, kk)
    if k < 2:
        return 0.0
    order = np.flip(p.argsort(axis=-1), axis=-1)[:, :k]
    end = traj[np.arange(b)[:, None], order, -1]  # [B, k, 2]
    dist = np.linalg.norm(end[:, :, None] - end[:, None], axis=-1)  # [B, k, k]
    return float(dist.sum(axis=(1, 2)).mean() / (k * (k - 1)))


def roughness(traj: np.ndarray | torch.Tensor, from_origin: bool = True) -> float:
    """Smoothness figure: the mean norm (m) of the second difference of the points ``[0, p_1, ..., p_T]``
    (the agent starts at the origin of its frame), over every trajectory of ``traj`` [..., T, 2]. For
    2 Hz ground truth it is the change of displacement per step; a zig-zag prediction reads much higher.
    ``from_origin=False`` leaves the origin out (``[p_1, ..., p_T]``): for trajectories in a global frame,
    where it is unchanged by the frame."""
    t = _np(traj)
    if from_origin:
        t = np.concatenate([np.zeros_like(t[..., :1, :]), t], axis=-2)
    return float(np.linalg.norm(t[..., 2:, :] - 2 * t[..., 1:-1, :] + t[..., :-2, :], axis=-1).mean())


def fusion_diagnostics(
    traj: np.ndarray | torch.Tensor,
    logits: np.ndarray | torch.Tensor,
    hyp_traj: np.ndarray | torch.Tensor,
    hyp_logits: np.ndarray | torch.Tensor,
    target: np.ndarray | torch.Tensor,
    k: int = 5,
    miss_tolerance: float = 2.0,
) -> dict[str, float]:
    """What a fusion does with its inputs, on one batch or split.

    traj [B, K, T, 2], logits [B, K]: the fused output; hyp_traj [B, N, K_b, T, 2], hyp_logits [B, N, K_b]:
    each of the N branches' own hypotheses; target [B, T, 2]. Returns (``k`` = 5 gives the ``_5`` keys):

    - ``branch{i}_minADE_k``, ``branch{i}_MissRate_k``: branch i's hypotheses scored as a prediction of their
      own (ranked by the branch's logits);
    - ``union_minADE_k``, ``union_MissRate_k``: the k most probable of all N x K_b hypotheses, each ranked by
      its branch's own probability (the fusion that needs no training);
    - ``union_oracle_minADE``, ``union_oracle_MissRate``: the best of all N x K_b hypotheses (what the
      inputs contain; a bound no k-mode output can be held to when N x K_b > k);
    - ``fused_minADE_k``, ``fused_MissRate_k``, ``fused_spread`` (``mode_spread`` of the top k),
      ``fused_roughness``, ``branch{i}_spread``, ``branch{i}_roughness``, ``target_roughness``.
    """
    ht, hl = _np(hyp_traj), _np(hyp_logits)
    if ht.ndim != 5 or hl.shape != ht.shape[:3]:
        raise ValueError(f"hyp_traj must be [B, N, K_b, T, 2] and hyp_logits [B, N, K_b], got {ht.shape} "
                         f"and {hl.shape}")
    tgt = _np(target)
    ks = (k,)
    out: dict[str, float] = {}

    def put(prefix: str, values: dict[str, float], keys: tuple[str, ...] = ("minADE", "MissRate")) -> None:
        for name in keys:
            out[f"{prefix}_{name}_{k}"] = values[f"{name}_{k}"]

    put("fused", prediction_metrics(traj, logits, tgt, ks, miss_tolerance))
    out["fused_spread"] = mode_spread(traj, logits, k)
    out["fused_roughness"] = roughness(traj)
    b, n, kb = hl.shape
    for i in range(n):
        put(f"branch{i}", prediction_metrics(ht[:, i], hl[:, i], tgt, ks, miss_tolerance))
        out[f"branch{i}_spread"] = mode_spread(ht[:, i], hl[:, i], k)
        out[f"branch{i}_roughness"] = roughness(ht[:, i])
    # log-softmax within each branch: every branch's hypotheses are a distribution of their own
    logp = hl - hl.max(axis=-1, keepdims=True)
    logp = logp - np.log(np.exp(logp).sum(axis=-1, keepdims=True))
    union_t, union_p = ht.reshape(b, n * kb, *ht.shape[3:]), logp.reshape(b, n * kb)
    put("union", prediction_metrics(union_t, union_p, tgt, ks, miss_tolerance))
    oracle = prediction_metrics(union_t, union_p, tgt, (n * kb,), miss_tolerance)
    out["union_oracle_minADE"] = oracle[f"minADE_{n * kb}"]
    out["union_oracle_MissRate"] = oracle[f"MissRate_{n * kb}"]
    out["target_roughness"] = roughness(tgt)
    return out
