"""Compact per-split sample index: everything a training step needs except the images.

Built once with the devkit (``build_index``) and stored as one ``.npz`` file (no pickles), so DataLoader
workers never hold the ``NuScenes`` object. Per sample (one challenge agent at one keyframe):

- ``instance_tokens``, ``sample_tokens``, ``map_names``, ``categories``: [N] str
- ``translation``: [N, 2] float64 global x, y; ``rotation``: [N, 4] float64 (w, x, y, z); ``yaw``: [N]
- ``state``: [N, 3] float32 ``[speed, acceleration, heading_change_rate]`` from ``PredictHelper``
  (``get_velocity_for_agent``, ``get_acceleration_for_agent``, ``get_heading_change_rate_for_agent``),
  NaN replaced by 0; ``state_valid``: [N, 3] bool, False where the devkit gave NaN
- ``future``: [N, 12, 2] float64, exactly ``helper.get_future_for_agent(inst, sample, 6,
  in_agent_frame=True)`` (agent heading +y, right side +x)
- ``past``: [N, 4, 3] float32, the last 2 s before the keyframe, newest first: x, y exactly
  ``helper.get_past_for_agent(inst, sample, 2, in_agent_frame=True)``, and the heading relative to the
  agent's (radians, in (-pi, pi]); ``past_valid``: [N, 4] bool, False beyond the agent's first annotation
  (those rows are 0). An index of format 1 (written before the past was stored) loads with
  ``past_valid`` all False and ``meta["past"] = False``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from data.atomic import atomic_open

INDEX_FORMAT = "parallelnet-sample-index/2"
OLD_FORMATS = ("parallelnet-sample-index/1",)  # no past: loads with past_valid all False
FUTURE_SECONDS = 6.0
FUTURE_STEPS = 12
HISTORY_SECONDS = 2.0
HISTORY_STEPS = 4  # at the keyframes' 2 Hz
HISTORY_BRANCH = "history"  # the branch name of the vector encoder over the agent's past (no image)


@dataclass
class SampleIndex:
    """Per-sample arrays (see the module docstring for names and shapes) and where they came from."""

    instance_tokens: np.ndarray
    sample_tokens: np.ndarray
    map_names: np.ndarray
    categories: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray
    yaw: np.ndarray
    state: np.ndarray
    state_valid: np.ndarray
    future: np.ndarray
    past: np.ndarray | None = None  # [N, HISTORY_STEPS, 3]; None: zeros, past_valid all False
    past_valid: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)  # dataroot, version, split, format, past

    _ARRAYS = (
        "instance_tokens",
        "sample_tokens",
        "map_names",
        "categories",
        "translation",
        "rotation",
        "yaw",
        "state",
        "state_valid",
        "future",
        "past",
        "past_valid",
    )

    def __post_init__(self) -> None:
        n = len(self.instance_tokens)
        if self.past is None or self.past_valid is None:
            self.past = np.zeros((n, HISTORY_STEPS, 3), np.float32)
            self.past_valid = np.zeros((n, HISTORY_STEPS), bool)
            self.meta = {**self.meta, "past": False}
        for name in self._ARRAYS:
            if len(getattr(self, name)) != n:
                raise ValueError(f"SampleIndex.{name} has {len(getattr(self, name))} rows, expected {n}")

    def __len__(self) -> int:
        return len(self.instance_tokens)

    @property
    def tokens(self) -> list[str]:
        """``"<instance>_<sample>"`` per row (the prediction challenge's token format)."""
        return [f"{i}_{s}" for i, s in zip(self.instance_tokens, self.sample_tokens, strict=True)]

    def subset(self, rows: np.ndarray | list[int]) -> SampleIndex:
        """A new index with the given rows (e.g. for a quick run)."""
        rows = np.asarray(rows, dtype=np.int64)
        return SampleIndex(**{n: getattr(self, n)[rows] for n in self._ARRAYS}, meta=dict(self.meta))

    def save(self, path: str | Path) -> Path:
        """Write to ``path`` (``.npz``) atomically: a temporary file in the same folder, then a rename."""
        path = Path(path)
        with atomic_open(path, "wb") as fh:
            np.savez(
                fh,
                **{n: getattr(self, n) for n in self._ARRAYS},
                meta=np.array(json.dumps({**self.meta, "format": INDEX_FORMAT})),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> SampleIndex:
        """Read a file written by ``save``; a wrong or damaged file raises ``ValueError`` with the fix."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"sample index {path} does not exist; build it with `parallelnet rasterize --index-only "
                f"--dataroot D --version V --split S --out FOLDER` or data.index.build_index(...).save(path)"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {n: z[n] for n in cls._ARRAYS if n in z.files or n not in ("past", "past_valid")}
        except Exception as exc:  # zipfile/KeyError/ValueError: all mean "not a readable index"
            raise ValueError(
                f"{path} is not a readable sample index ({exc}); delete it and rebuild it"
            ) from exc
        if meta.get("format") != INDEX_FORMAT and meta.get("format") not in OLD_FORMATS:
            raise ValueError(
                f"{path} has index format {meta.get('format')!r}, expected {INDEX_FORMAT!r}; rebuild it"
            )
        return cls(**arrays, meta=meta)


def _agent_row(helper: Any, tok: str, split: str, dataroot: str | Path, version: str) -> tuple:
    """One agent's row of the index from the devkit's ``PredictHelper``: (instance, sample, map name,
    category, translation [2], rotation [4], state [3] (NaN where undefined), future [12, 2])."""
    try:
        instance, sample = tok.split("_")
    except ValueError:
        raise ValueError(f"split {split!r} token {tok!r} is not '<instance>_<sample>'") from None
    if (sample, instance) not in helper.inst_sample_to_ann:
        raise ValueError(
            f"split {split!r} lists {tok!r} but {dataroot} ({version}) has no annotation for it; "
            f"the split file does not belong to this dataset version"
        )
    ann = helper.get_sample_annotation(instance, sample)
    fut = helper.get_future_for_agent(instance, sample, FUTURE_SECONDS, in_agent_frame=True)
    if fut.shape != (FUTURE_STEPS, 2):
        raise ValueError(
            f"agent {tok!r} has {len(fut)} future positions in {FUTURE_SECONDS:g} s, the "
            f"challenge needs {FUTURE_STEPS}; remove it from the split file"
        )
    state = (
        helper.get_velocity_for_agent(instance, sample),
        helper.get_acceleration_for_agent(instance, sample),
        helper.get_heading_change_rate_for_agent(instance, sample),
    )
    return (instance, sample, helper.get_map_name_from_sample_token(sample), ann["category_name"],
            ann["translation"][:2], ann["rotation"], state, fut, _past(helper, instance, sample, ann))


def _past(helper: Any, instance: str, sample: str, ann: dict[str, Any]) -> np.ndarray:
    """[HISTORY_STEPS, 4]: x, y (agent frame, the devkit's), relative heading, valid; newest first."""
    from data.raster import quaternion_yaw_wxyz

    xy = np.asarray(helper.get_past_for_agent(instance, sample, HISTORY_SECONDS, in_agent_frame=True))
    records = helper.get_past_for_agent(instance, sample, HISTORY_SECONDS, in_agent_frame=False,
                                        just_xy=False)
    out = np.zeros((HISTORY_STEPS, 4), np.float64)
    k = min(len(records), HISTORY_STEPS, len(xy))
    if k:
        yaws = quaternion_yaw_wxyz(np.asarray([r["rotation"] for r in records[:k]], np.float64))
        rel = yaws - quaternion_yaw_wxyz(np.asarray([ann["rotation"]], np.float64))[0]
        out[:k, :2] = xy[:k]
        out[:k, 2] = np.arctan2(np.sin(rel), np.cos(rel))
        out[:k, 3] = 1.0
    return out


def build_index(dataroot: str | Path, version: str, split: str) -> SampleIndex:
    """Build the index of ``split``'s prediction-challenge agents with the devkit.

    :param dataroot: nuScenes dataroot.
    :param version: dataset version folder, e.g. ``v1.0-mini``.
    :param split: a prediction challenge split (``mini_train``, ``mini_val``, ``train``, ``train_val``,
        ``val``).
    :return: the index, rows in the split file's order.
    :raises ValueError: the split is unknown/empty, or an agent has fewer than 12 future positions.
    """
    from data.nuscenes_io import open_nuscenes, split_tokens

    nusc, helper = open_nuscenes(dataroot, version)
    tokens = split_tokens(split, dataroot)
    if not tokens:  # split_tokens raises on empty splits; keep the guarantee here too
        raise ValueError(f"split {split!r} of {dataroot} has no prediction-challenge agents")
    n = len(tokens)
    inst, samp = np.empty(n, dtype=object), np.empty(n, dtype=object)
    maps, cats = np.empty(n, dtype=object), np.empty(n, dtype=object)
    trans = np.zeros((n, 2), np.float64)
    rot = np.zeros((n, 4), np.float64)
    state = np.zeros((n, 3), np.float64)
    future = np.zeros((n, FUTURE_STEPS, 2), np.float64)
    past = np.zeros((n, HISTORY_STEPS, 4), np.float64)
    for i, tok in enumerate(tokens):
        inst[i], samp[i], maps[i], cats[i], trans[i], rot[i], state[i], future[i], past[i] = _agent_row(
            helper, tok, split, dataroot, version)
    from data.raster import quaternion_yaw_wxyz

    valid = np.isfinite(state)
    return SampleIndex(
        instance_tokens=inst.astype(str),
        sample_tokens=samp.astype(str),
        map_names=maps.astype(str),
        categories=cats.astype(str),
        translation=trans,
        rotation=rot,
        yaw=quaternion_yaw_wxyz(rot),
        state=np.where(valid, state, 0.0).astype(np.float32),
        state_valid=valid,
        future=future,
        past=past[..., :3].astype(np.float32),
        past_valid=past[..., 3] > 0,
        meta={
            "dataroot": str(Path(dataroot).resolve()),
            "version": version,
            "split": split,
            "format": INDEX_FORMAT,
            "past": True,
        },
    )
