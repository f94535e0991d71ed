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
