"""The prediction challenge's submission format: build it from agent-frame model output, validate it the
way the challenge server would (plus the mistakes it scores silently).

A submission is a JSON list of the devkit's ``Prediction(...).serialize()`` dicts in global coordinates;
``data.devkit_eval.score_submission`` scores it with the devkit's ``compute_metrics``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

SECONDS = 6
FREQUENCY_HZ = 2
NUM_STEPS = SECONDS * FREQUENCY_HZ  # 12 future points, as the challenge
MAX_MODES = 25  # nuscenes.eval.prediction.data_classes.MAX_NUMBER_OF_MODES
# A real agent moves well under this in the first 0.5 s step; agent-frame predictions miss by ~|position|.
FRAME_CHECK_MAX_START_OFFSET_M = 50.0
# Predicted points must lie near the ground-truth futures' extent (margin in metres).
FRAME_CHECK_EXTENT_MARGIN_M = 200.0


class SubmissionError(ValueError):
    """A submission that the challenge would reject or score meaninglessly; the message says the fix."""


def to_global_predictions(
    trajectories: np.ndarray,
    probabilities: np.ndarray,
    instance_tokens: Sequence[str],
    sample_tokens: Sequence[str],
    translations: np.ndarray,
    rotations: np.ndarray,
) -> list[dict[str, Any]]:
    """Agent-frame model output -> the challenge's serialized global-frame predictions.

    :param trajectories: [B, K, 12, 2] agent frame (the devkit's: heading along +y), metres.
    :param probabilities: [B, K] mode probabilities (used only for ranking by the metrics).
    :param instance_tokens: B instance tokens.
    :param sample_tokens: B sample tokens.
    :param translations: [B, 2 or 3] the agent's global position at the sample.
    :param rotations: [B, 4] the agent's global rotation quaternion (w, x, y, z).
    :return: B dicts ``Prediction(...).serialize()`` with ``prediction`` [K, 12, 2] in global coordinates.
    """
    from nuscenes.eval.prediction.data_classes import Prediction
    from nuscenes.prediction.helper import convert_local_coords_to_global

    trajectories = np.asarray(trajectories, dtype=np.float64)
    probabilities = np.asarray(probabilities, dtype=np.float64)
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise SubmissionError(f"trajectories must be [B, K, {NUM_STEPS}, 2]; got {tuple(trajectories.shape)}")
    b, k, t, _ = trajectories.shape
    if t != NUM_STEPS:
        raise SubmissionError(
            f"the challenge scores {NUM_STEPS} future steps (6 s at 2 Hz); the model "
            f"predicts {t}. Train with a 12-step head."
        )
    if k > MAX_MODES:
        raise SubmissionError(
            f"the challenge accepts at most {MAX_MODES} modes; the model predicts {k}. "
            "Set model.num_modes <= 25."
        )
    if probabilities.shape != (b, k):
        raise SubmissionError(f"probabilities must be [B, K] = [{b}, {k}]; got {tuple(probabilities.shape)}")
    if not (len(instance_tokens) == len(sample_tokens) == len(translations) == len(rotations) == b):
        raise SubmissionError("tokens, translations and rotations must have one entry per trajectory set")
    out = []
    for i in range(b):
        translation = tuple(float(v) for v in translations[i])
        rotation = tuple(float(v) for v in rotations[i])
        modes = np.stack(
            [convert_local_coords_to_global(trajectories[i, m], translation, rotation) for m in range(k)]
        )
        out.append(
            Prediction(
                str(instance_tokens[i]), str(sample_tokens[i]), modes, probabilities[i].copy()
            ).serialize()
        )
    return out


def validate_submission(
    predictions: Sequence[dict[str, Any]],
    helper: Any,
    *,
    expected_tokens: Iterable[str] | None = None,
    check_frame: bool = True,
) -> None:
    """Check a submission the way the challenge server would, plus the mistakes it scores silently.

    Every entry must deserialize with the devkit's ``Prediction`` (``is_valid``: ndarray shapes,
    ``<= 25`` modes, one probability a mode), have exactly 12 finite steps, name an (instance, sample)
    of the dataset once, and, when ``expected_tokens`` is given, the set of entries must be exactly
    that split. With ``check_frame`` the predictions are compared with the agents' positions and the
    ground-truth extent: agent-frame (local) coordinates are refused, since the devkit would score
    them into minADE values of hundreds or thousands of metres.

    :param predictions: list of ``Prediction.serialize()`` dicts.
    :param helper: the devkit's ``PredictHelper`` of the dataset the submission is for.
    :raises SubmissionError: naming the first problem and its fix.
    """
    if not isinstance(predictions, (list, tuple)) or not predictions:
        raise SubmissionError("a submission is a non-empty JSON list of Prediction(...).serialize() dicts")
    seen: set[tuple[str, str]] = set()
    parsed = []
    for i, entry in enumerate(predictions):
        pred = _parsed_entry(i, entry)
        key = (pred.instance, pred.sample)
        if key in seen:
            raise SubmissionError(f"entry {i}: agent {pred.instance}_{pred.sample} is predicted twice")
        seen.add(key)
        if (pred.sample, pred.instance) not in helper.inst_sample_to_ann:
            raise SubmissionError(
                f"entry {i}: {pred.instance}_{pred.sample} is not an annotation of this dataset; "
                "score a submission against the dataroot/version it was made for"
            )
        parsed.append(pred)
    if expected_tokens is not None:
        expected = {tuple(t.split("_")) for t in expected_tokens}
        if seen != expected:
            lack, extra = expected - seen, seen - expected
            raise SubmissionError(
                f"the submission does not cover the split: {len(lack)} agents missing, {len(extra)} not in "
                f"it (e.g. {'_'.join(next(iter(lack or extra)))}); predict every '<instance>_<sample>' "
                "of get_prediction_challenge_split"
            )
    if check_frame:
        _check_global_frame(parsed, helper)


def _parsed_entry(i: int, entry: dict[str, Any]) -> Any:
    """Entry ``i`` as the devkit's ``Prediction``, with 12 finite steps a mode; ``SubmissionError`` else."""
    from nuscenes.eval.prediction.data_classes import Prediction

    missing = {"instance", "sample", "prediction", "probabilities"} - set(entry)
    if missing:
        raise SubmissionError(f"entry {i} lacks {sorted(missing)}; write Prediction(...).serialize()")
    try:
        pred = Prediction.deserialize(entry)
    except ValueError as err:  # the devkit's is_valid
        raise SubmissionError(f"entry {i} ({entry['instance']}_{entry['sample']}): {err}") from err
    if pred.prediction.shape[1:] != (NUM_STEPS, 2):
        raise SubmissionError(
            f"entry {i} ({pred.instance}_{pred.sample}): prediction has shape "
            f"{tuple(pred.prediction.shape)}; each mode must be [{NUM_STEPS}, 2] (6 s at 2 Hz, x/y)"
        )
    if not (np.all(np.isfinite(pred.prediction)) and np.all(np.isfinite(pred.probabilities))):
        raise SubmissionError(f"entry {i} ({pred.instance}_{pred.sample}): non-finite values")
    return pred


def _check_global_frame(parsed: list[Any], helper: Any) -> None:
    """Refuse predictions that look agent-frame: the first point a median of more than
    ``FRAME_CHECK_MAX_START_OFFSET_M`` from the agent, or fewer than half inside the ground truth's extent."""
    starts = np.empty(len(parsed))
    pred_lo, pred_hi = np.full(2, np.inf), np.full(2, -np.inf)
    gt_lo, gt_hi = np.full(2, np.inf), np.full(2, -np.inf)
    for i, pred in enumerate(parsed):
        ann = helper.get_sample_annotation(pred.instance, pred.sample)
        position = np.asarray(ann["translation"][:2], dtype=np.float64)
        starts[i] = np.min(np.linalg.norm(pred.prediction[:, 0] - position, axis=-1))
        gt = helper.get_future_for_agent(pred.instance, pred.sample, SECONDS, in_agent_frame=False)
        pts = np.concatenate([gt.reshape(-1, 2), position[None]]) if gt.size else position[None]
        gt_lo, gt_hi = np.minimum(gt_lo, pts.min(0)), np.maximum(gt_hi, pts.max(0))
        flat = pred.prediction.reshape(-1, 2)
        pred_lo, pred_hi = np.minimum(pred_lo, flat.min(0)), np.maximum(pred_hi, flat.max(0))
    lo, hi = gt_lo - FRAME_CHECK_EXTENT_MARGIN_M, gt_hi + FRAME_CHECK_EXTENT_MARGIN_M
    n_in_extent = sum(int(np.all((p.prediction.reshape(-1, 2) >= lo) & (p.prediction.reshape(-1, 2) <= hi)))
                      for p in parsed)
    median_start = float(np.median(starts))
    frac_in = n_in_extent / len(parsed)
    if median_start > FRAME_CHECK_MAX_START_OFFSET_M or frac_in < 0.5:
        raise SubmissionError(
            "the predictions do not look like global coordinates: the first predicted point is a median "
            f"{median_start:.1f} m from the agent's current position (a real first step is a few metres), "
            f"and only {100 * frac_in:.0f}% of the predictions lie inside the ground-truth extent "
            f"x [{gt_lo[0]:.0f}, {gt_hi[0]:.0f}], y [{gt_lo[1]:.0f}, {gt_hi[1]:.0f}] "
            f"(+{FRAME_CHECK_EXTENT_MARGIN_M:.0f} m; predictions span "
            f"x [{pred_lo[0]:.0f}, {pred_hi[0]:.0f}], y [{pred_lo[1]:.0f}, {pred_hi[1]:.0f}]). "
            "Agent-frame trajectories must be mapped with "
            "nuscenes.prediction.helper.convert_local_coords_to_global(coords, translation, rotation)."
        )
