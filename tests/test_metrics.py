"""The vectorised metrics against the devkit's metric classes (nuscenes.eval.prediction.metrics)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean

from data.metrics import per_sample_metrics, prediction_metrics

KS = (1, 5, 10)


def _devkit(traj: np.ndarray, probs: np.ndarray, target: np.ndarray, tol: float) -> dict[str, float]:
    metrics = [MinADEK(list(KS), [RowMean()]), MinFDEK(list(KS), [RowMean()]),
               MissRateTopK(list(KS), [RowMean()], tolerance=tol)]
    names = ("minADE", "minFDE", "MissRate")
    rows: dict[str, list[np.ndarray]] = {n: [] for n in names}
    for i in range(len(traj)):
        pred = Prediction("inst", "samp", traj[i], probs[i])
        for name, m in zip(names, metrics, strict=True):
            rows[name].append(m(target[i], pred))
    out = {}
    for name in names:
        agg = RowMean()(np.concatenate(rows[name], axis=0))
        out.update({f"{name}_{k}": v for k, v in zip(KS, agg, strict=True)})
    return out


@pytest.mark.parametrize("k,seed,ties", [(12, 0, False), (3, 1, False), (1, 2, False), (25, 3, False),
                                         (12, 4, True)])
@pytest.mark.parametrize("tol", [2.0, 0.7])
def test_agrees_with_devkit_metric_classes(k: int, seed: int, ties: bool, tol: float) -> None:
    rng = np.random.default_rng(seed)
    b = 64
    target = rng.normal(size=(b, 12, 2)).cumsum(1)
    traj = target[:, None] + rng.normal(scale=rng.uniform(0.1, 2.0, size=(b, k, 1, 1)), size=(b, k, 12, 2))
    probs = rng.dirichlet(np.ones(k), size=b)
    if ties:  # equal probabilities: the ranking must break ties the devkit's way
        probs = np.round(probs * 4) / 4
    ours = prediction_metrics(torch.from_numpy(traj).float(), probs, torch.from_numpy(target).float(),
                              KS, miss_tolerance=tol)
    ref = _devkit(traj.astype(np.float32).astype(np.float64), probs,
                  target.astype(np.float32).astype(np.float64), tol)
    assert set(ours) == set(ref)
    for name in ref:
        assert ours[name] == pytest.approx(ref[name], abs=1e-6), name


def test_metric_definitions_on_a_hand_made_case() -> None:
    target = np.zeros((1, 12, 2))
    traj = np.zeros((1, 3, 12, 2))
    traj[0, 0, :, 0] = 3.0   # most likely, 3 m off everywhere
    traj[0, 1, -1, 0] = 1.0  # least likely, only the end 1 m off
    traj[0, 2, :, 0] = 0.5   # middle
    probs = np.array([[0.6, 0.1, 0.3]])
    m = per_sample_metrics(traj, probs, target, ks=(1, 2, 3))
    assert m["minADE_1"][0] == pytest.approx(3.0) and m["minADE_2"][0] == pytest.approx(0.5)
    assert m["minADE_3"][0] == pytest.approx(1 / 12)
    assert m["minFDE_1"][0] == pytest.approx(3.0) and m["minFDE_3"][0] == pytest.approx(0.5)
    assert m["MissRate_1"][0] == 1.0 and m["MissRate_2"][0] == 0.0


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValueError, match="probs must be"):
        prediction_metrics(np.zeros((2, 3, 12, 2)), np.zeros((2, 4)), np.zeros((2, 12, 2)))
    with pytest.raises(ValueError, match="target must be"):
        prediction_metrics(np.zeros((2, 3, 12, 2)), np.zeros((2, 3)), np.zeros((2, 6, 2)))


def test_mode_spread_and_roughness_measure_what_they_say() -> None:
    from data.metrics import mode_spread, roughness

    t = np.arange(1, 13, dtype=np.float64)
    straight = np.stack([np.zeros(12), 2.0 * t], axis=-1)  # constant velocity along +y
    left = straight + np.stack([-t / 4, np.zeros(12)], axis=-1)  # ends 3 m to the left
    traj = np.stack([straight, left, straight])[None]  # [1, 3, 12, 2]
    probs = np.array([[0.5, 0.3, 0.2]])
    assert mode_spread(traj, probs, k=2) == pytest.approx(3.0)
    # three modes: pairs (s, l) = 3, (s, s) = 0, (l, s) = 3 -> mean over the 6 ordered pairs = 2
    assert mode_spread(traj, probs, k=3) == pytest.approx(2.0)
    assert mode_spread(np.repeat(traj[:, :1], 3, axis=1), probs, k=3) == 0.0
    assert mode_spread(traj[:, :1], probs[:, :1]) == 0.0
    assert roughness(straight) == pytest.approx(0.0)
    zigzag = straight + np.stack([0.5 * (-1.0) ** t, np.zeros(12)], axis=-1)
    # second differences of +-0.5 m alternation are 2 m, except at the origin's end (1.5 m)
    assert roughness(zigzag) == pytest.approx((1.5 + 2.0 * 10) / 11)


def test_fusion_diagnostics_union_and_branches() -> None:
    from data.metrics import fusion_diagnostics

    rng = np.random.default_rng(3)
    b, n, kb = 64, 3, 4
    target = rng.normal(size=(b, 12, 2)) * 5
    noise = rng.normal(size=(b, n, kb, 12, 2)) * rng.uniform(0.5, 6, size=(1, n, 1, 1, 1))
    hyp = target[:, None, None] + noise
    hl = rng.normal(size=(b, n, kb))
    fused, fl = hyp[:, 0, :3], hl[:, 0, :3]
    d = fusion_diagnostics(fused, fl, hyp, hl, target, k=3)
    for i in range(n):
        ref = prediction_metrics(hyp[:, i], hl[:, i], target, (3,))
        assert d[f"branch{i}_minADE_3"] == pytest.approx(ref["minADE_3"])
        assert d[f"branch{i}_MissRate_3"] == pytest.approx(ref["MissRate_3"])
    assert d["fused_minADE_3"] == pytest.approx(prediction_metrics(fused, fl, target, (3,))["minADE_3"])
    # the oracle is the best of all n * kb hypotheses, at least as good as any top-3 pick
    ade = np.linalg.norm(hyp - target[:, None, None], axis=-1).mean(-1).reshape(b, -1).min(-1).mean()
    assert d["union_oracle_minADE"] == pytest.approx(ade)
    assert d["union_oracle_minADE"] <= min(d["union_minADE_3"], *(d[f"branch{i}_minADE_3"] for i in range(n)))
    # the union ranks by each branch's own softmax, not raw logits: shifting one branch's logits is a no-op
    shifted = hl.copy()
    shifted[:, 1] += 100.0
    assert fusion_diagnostics(fused, fl, hyp, shifted, target, k=3)["union_minADE_3"] == d["union_minADE_3"]
    with pytest.raises(ValueError, match="hyp_traj"):
        fusion_diagnostics(fused, fl, hyp[:, 0], hl, target)
