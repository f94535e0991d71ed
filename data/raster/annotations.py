"""Every sample annotation as compact arrays (picklable, no devkit objects)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from data.raster.config import BUFFER_S, UnknownTokenError
from data.raster.geometry import category_code, quaternion_yaw_wxyz


@dataclass
class AnnotationTable:
    """Every sample annotation as flat arrays, grouped by sample in ``sample['anns']`` order.

    ``start[s]:start[s]+count[s]`` are sample ``s``'s annotations; ``prev`` indexes the instance's previous
    annotation (-1 at a track's start); ``timestamp`` is the annotation's sample timestamp (us).
    """

    sample_index: dict[str, int]
    sample_map: list[str]
    start: np.ndarray  # [S] int64
    count: np.ndarray  # [S] int64
    instance_index: dict[str, int]
    instance: np.ndarray  # [A] int64
    xy: np.ndarray  # [A, 2] float64
    yaw: np.ndarray  # [A] float64
    size_wl: np.ndarray  # [A, 2] float64 (width, length)
    category: np.ndarray  # [A] int8 (vehicle/object/human, -1 other)
    category_names: list[str]  # per annotation index: only kept for error messages of unknown categories
    prev: np.ndarray  # [A] int64
    timestamp: np.ndarray  # [A] int64

    @classmethod
    def from_nuscenes(cls, nusc: Any) -> AnnotationTable:
        """Build from a devkit ``NuScenes`` object (one pass over its tables)."""
        log_loc = {r["token"]: r["location"] for r in nusc.log}
        scene_loc = {r["token"]: log_loc[r["log_token"]] for r in nusc.scene}
        ann_rec = {r["token"]: r for r in nusc.sample_annotation}
        inst_index = {r["token"]: i for i, r in enumerate(nusc.instance)}
        order: list[str] = []
        starts, counts, smap = [], [], []
        sample_index: dict[str, int] = {}
        stamps: list[int] = []
        for s, rec in enumerate(nusc.sample):
            sample_index[rec["token"]] = s
            smap.append(scene_loc[rec["scene_token"]])
            starts.append(len(order))
            counts.append(len(rec["anns"]))
            order.extend(rec["anns"])
            stamps.extend([int(rec["timestamp"])] * len(rec["anns"]))
        new_index = {tok: i for i, tok in enumerate(order)}
        recs = [ann_rec[t] for t in order]
        n = len(recs)
        cat_names = [r["category_name"] for r in recs]
        xy = np.array([r["translation"][:2] for r in recs], dtype=np.float64).reshape(n, 2)
        rot = np.array([r["rotation"] for r in recs], dtype=np.float64).reshape(n, 4)
        size = np.array([r["size"][:2] for r in recs], dtype=np.float64).reshape(n, 2)
        return cls(
            sample_index=sample_index,
            sample_map=smap,
            start=np.asarray(starts, np.int64),
            count=np.asarray(counts, np.int64),
            instance_index=inst_index,
            instance=np.array([inst_index[r["instance_token"]] for r in recs], np.int64),
            xy=xy,
            yaw=quaternion_yaw_wxyz(rot) if n else np.zeros(0),
            size_wl=size,
            category=np.array([category_code(c) for c in cat_names], np.int8),
            category_names=cat_names,
            prev=np.array([new_index.get(r["prev"], -1) if r["prev"] else -1 for r in recs], np.int64),
            timestamp=np.asarray(stamps, np.int64),
        )

    def sample_id(self, sample_token: str) -> int:
        try:
            return self.sample_index[sample_token]
        except KeyError:
            raise UnknownTokenError(
                f"sample token {sample_token!r} is not in this dataset; check --dataroot/--version and that "
                f"the token comes from the same dataset (tokens are '<instance>_<sample>' in split files)"
            ) from None

    def annotation_id(self, instance_token: str, sample_token: str) -> int:
        """Index of the annotation of ``instance_token`` in ``sample_token``."""
        s = self.sample_id(sample_token)
        inst = self.instance_index.get(instance_token)
        if inst is None:
            raise UnknownTokenError(f"instance token {instance_token!r} is not in this dataset")
        lo, n = int(self.start[s]), int(self.count[s])
        hit = np.flatnonzero(self.instance[lo : lo + n] == inst)
        if hit.size == 0:
            raise UnknownTokenError(
                f"instance {instance_token!r} has no annotation in sample {sample_token!r}"
            )
        return lo + int(hit[0])

    def past(self, ann: int, seconds: float) -> list[int]:
        """``PredictHelper._iterate(ann, seconds, 'prev')``: older annotations, newest first."""
        if seconds == 0:
            return []
        swb = seconds + BUFFER_S
        t0 = self.timestamp[ann]
        out: list[int] = []
        elapsed, cur, max_n = 0.0, ann, int(2 * seconds)
        while elapsed <= swb and len(out) < max_n:
            nxt = int(self.prev[cur])
            if nxt < 0:
                break
            cur = nxt
            elapsed = abs(int(self.timestamp[cur]) - int(t0)) / 1e6
            if elapsed < swb:
                out.append(cur)
        return out
