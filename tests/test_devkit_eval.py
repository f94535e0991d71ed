"""The lean OffRoadRate equals the devkit's own class; score_submission wraps the devkit's compute_metrics."""

from __future__ import annotations

import gc
from pathlib import Path

import numpy as np
import pytest
from nuscenes.eval.prediction.compute_metrics import compute_metrics
from nuscenes.eval.prediction.config import load_prediction_config
from nuscenes.eval.prediction.data_classes import Prediction
from nuscenes.eval.prediction.metrics import OffRoadRate, flatten_metrics
from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle

from data.devkit_eval import LeanOffRoadRate, score_submission
from data.nuscenes_io import MAP_EXTENTS, open_nuscenes, split_tokens

VERSION = "v1.0-mini"


def _predictions(root: Path, helper) -> list[dict]:
    """Ground truth, the devkit baselines, and noisy multi-mode variants that leave the road sometimes."""
    rng = np.random.default_rng(0)
    cv, oracle = ConstantVelocityHeading(6, helper), PhysicsOracle(6, helper)
    toks = split_tokens("mini_train", root)[::4] + split_tokens("mini_val", root)
    preds = []
    for i, tok in enumerate(toks):
        inst, samp = tok.split("_")
        gt = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
        modes = gt[None] + rng.normal(0, 1.0 + (i % 4), size=(5, 12, 2)).cumsum(axis=1) * 0.4
        preds.append(Prediction(inst, samp, gt[None], np.ones(1)).serialize())
        preds.append(Prediction(inst, samp, modes, rng.random(5)).serialize())
        preds.append((cv if i % 2 else oracle)(tok).serialize())
    return preds


@pytest.fixture(scope="module")
def devkit_config(mini_world: Path):
    """The devkit's own predict_2020_icra config, with its full-size OffRoadRate (about 3 GB, ~15 s)."""
    _, helper = open_nuscenes(mini_world, VERSION)
    config = load_prediction_config(helper, "predict_2020_icra.json")
    yield config
    del config
    gc.collect()


def test_lean_offroad_equals_devkit_class(mini_world: Path, devkit_config) -> None:
    _, helper = open_nuscenes(mini_world, VERSION)
    full = next(m for m in devkit_config.metrics if isinstance(m, OffRoadRate))
    lean = LeanOffRoadRate(helper, full.aggregators)
    for name, (w, h) in MAP_EXTENTS.items():
        big, small = full.drivable_area_polygons[name], lean.drivable_area_polygons[name]
        assert big.shape == (round(h * 10), round(w * 10))
        rows, cols = small.shape
        assert rows * cols < big.size / 4  # it really is lean
        assert np.array_equal(big[:rows, :cols], small)
        assert not big[rows:].any() and not big[:, cols:].any()  # nothing drivable outside the lean part
    preds = [Prediction.deserialize(p) for p in _predictions(mini_world, helper)]
    got = np.array([lean(None, p)[0] for p in preds])
    want = np.array([full(None, p)[0] for p in preds])
    assert np.array_equal(got, want)
    assert 0.05 < (got > 0).mean() < 0.95  # the comparison covers both on-road and off-road modes


def test_score_submission_matches_devkit_compute_metrics(mini_world: Path, devkit_config) -> None:
    _, helper = open_nuscenes(mini_world, VERSION)
    preds = _predictions(mini_world, helper)
    want = flatten_metrics(compute_metrics(preds, helper, devkit_config), devkit_config.metrics)
    got = score_submission(preds, helper)
    assert got.keys() == want.keys()
    assert {"MinADEK_1", "MinADEK_5", "MinFDEK_10", "MissRateTopK_2_5", "OffRoadRate"} <= got.keys()
    for k in want:
        assert np.allclose(got[k], want[k], rtol=0, atol=1e-12), k


def test_score_submission_ground_truth_and_errors(mini_world: Path) -> None:
    _, helper = open_nuscenes(mini_world, VERSION)
    preds = []
    for tok in split_tokens("mini_val", mini_world):
        inst, samp = tok.split("_")
        gt = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
        preds.append(Prediction(inst, samp, gt[None], np.ones(1)).serialize())
    m = score_submission(preds, helper)
    assert m["MinADEK_1"] == 0.0 and m["MinFDEK_1"] == 0.0 and m["MissRateTopK_2_1"] == 0.0
    assert m["OffRoadRate"][0] <= 0.01
    with pytest.raises(ValueError, match="empty submission"):
        score_submission([], helper)
    with pytest.raises(ValueError, match="predict_2020_icra"):
        score_submission(preds, helper, config_name="no_such_config")
