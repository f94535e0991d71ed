"""Scoring with the nuScenes devkit's own metrics, with a memory-lean OffRoadRate.

The devkit's ``OffRoadRate`` rasterises the drivable area of all four maps at their full hard-coded
size at 10 px/m (about 2.8 GB held, 14-18 s) even where a map holds nothing. ``LeanOffRoadRate``
renders, with the devkit's own geometry and polygon-filling calls, only the part of each map from
the origin to the furthest map node (origin kept at (0, 0)). Pixels outside that part hold no drivable
area in the full mask either, and an index beyond the lean mask counts as off-road exactly as an
empty pixel does, so every value equals the devkit's (tested on the mini world).

    from data.devkit_eval import score_submission
    metrics = score_submission(predictions, helper)      # {"MinADEK_1": ..., "OffRoadRate": [...], ...}
"""

from __future__ import annotations

import json
import math
import os
import threading
from typing import Any

import numpy as np
from nuscenes.eval.prediction import compute_metrics as _cm
from nuscenes.eval.prediction.config import PredictionConfig
from nuscenes.eval.prediction.metrics import (
    OffRoadRate,
    deserialize_aggregator,
    deserialize_metric,
    flatten_metrics,
)
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.prediction import PredictHelper

from data.nuscenes_io import MAP_EXTENTS

# The devkit's hard-coded map sizes (metres, [width, height]); get_map_mask renders these for patch_box=None.
PIXELS_PER_METRE = 10

_mask_cache: dict[str, dict[str, np.ndarray]] = {}
_lock = threading.Lock()


def lean_drivable_mask(map_api: NuScenesMap) -> np.ndarray:
    """The devkit's full-map drivable mask, cut after the furthest map node.

    Follows ``get_map_mask(None, 0, ['drivable_area'], None)`` step by step (the same patch, the same
    geometry calls, the same scale and translation floats, the devkit's own ``mask_for_polygons``), but
    allocates the canvas only up to the mapped extent, so its pixels are bit-identical to the top-left
    part of the full mask (``cv2.fillPoly`` clips at the canvas edge).

    :return: uint8 array [rows, cols] with rows = y * 10, cols = x * 10 (the OffRoadRate convention).
    """
    from shapely import affinity
    from shapely.geometry import MultiPolygon

    full_w, full_h = MAP_EXTENTS[map_api.map_name]
    patch_box = (full_w / 2, full_h / 2, full_h, full_w)
    canvas = tuple(np.round(np.array((patch_box[2], patch_box[3])) * PIXELS_PER_METRE).astype(np.int32))
    if not map_api.node:
        return np.zeros((1, 1), np.uint8)  # nothing mapped: every index is off-road, as in the full mask
    max_x = max(n["x"] for n in map_api.node)
    max_y = max(n["y"] for n in map_api.node)
    rows = int(min(canvas[0], math.ceil(max_y * PIXELS_PER_METRE) + 10))
    cols = int(min(canvas[1], math.ceil(max_x * PIXELS_PER_METRE) + 10))
    explorer = map_api.explorer
    layer_geom = explorer.get_map_geom(patch_box, 0, ["drivable_area"])[0][1]
    local_box = (0.0, 0.0, patch_box[2], patch_box[3])
    patch_x, patch_y, patch_h, patch_w = local_box
    patch = explorer.get_patch_coord(local_box)
    scale_height, scale_width = canvas[0] / patch_h, canvas[1] / patch_w
    trans_x, trans_y = -patch_x + patch_w / 2.0, -patch_y + patch_h / 2.0
    mask = np.zeros((rows, cols), np.uint8)
    for polygon in layer_geom:
        new_polygon = polygon.intersection(patch)
        if new_polygon.is_empty:
            continue
        new_polygon = affinity.affine_transform(new_polygon, [1.0, 0.0, 0.0, 1.0, trans_x, trans_y])
        new_polygon = affinity.scale(new_polygon, xfact=scale_width, yfact=scale_height, origin=(0, 0))
        if new_polygon.geom_type == "Polygon":
            new_polygon = MultiPolygon([new_polygon])
        mask = explorer.mask_for_polygons(new_polygon, mask)
    return mask


class LeanOffRoadRate(OffRoadRate):
    """Drop-in for the devkit's ``OffRoadRate`` that renders only each map's mapped extent."""

    @staticmethod
    def load_drivable_area_masks(helper: PredictHelper) -> dict[str, np.ndarray]:
        """Map name -> lean drivable mask (see ``lean_drivable_mask``), cached per dataroot."""
        root = os.path.abspath(helper.data.dataroot)
        with _lock:
            if root not in _mask_cache:
                _mask_cache[root] = {
                    name: lean_drivable_mask(NuScenesMap(root, map_name=name)) for name in MAP_EXTENTS
                }
            return _mask_cache[root]


def load_config(
    helper: PredictHelper, config_name: str = "predict_2020_icra", lean_offroad: bool = True
) -> PredictionConfig:
    """The devkit's prediction config ``config_name`` (with or without ``.json``), OffRoadRate made lean.

    Unlike ``load_prediction_config`` this never builds the devkit's full-size OffRoadRate when
    ``lean_offroad`` is set.
    """
    name = config_name if config_name.endswith(".json") else f"{config_name}.json"
    path = os.path.join(os.path.dirname(os.path.abspath(_cm.__file__)), "configs", name)
    if not os.path.exists(path):
        available = sorted(os.listdir(os.path.dirname(path)))
        raise ValueError(f"unknown devkit prediction config {config_name!r}; available: {available}")
    with open(path) as fh:
        content = json.load(fh)
    metrics = []
    for m in content["metrics"]:
        if m["name"] == "OffRoadRate" and lean_offroad:
            metrics.append(LeanOffRoadRate(helper, [deserialize_aggregator(a) for a in m["aggregators"]]))
        else:
            metrics.append(deserialize_metric(m, helper))
    return PredictionConfig(metrics, seconds=content["seconds"])


def score_submission(
    predictions: list[dict[str, Any]],
    helper: PredictHelper,
    config_name: str = "predict_2020_icra",
    lean_offroad: bool = True,
) -> dict[str, Any]:
    """Score a challenge submission with the devkit's ``compute_metrics`` and ``flatten_metrics``.

    :param predictions: ``Prediction(...).serialize()`` dicts; ``prediction`` is [modes, 12, 2] in global
        coordinates, ``probabilities`` [modes].
    :param helper: ``PredictHelper`` of the dataroot the predictions refer to.
    :return: the devkit's flattened names, e.g. ``MinADEK_5``, ``MissRateTopK_2_10``, ``OffRoadRate``
        (one-element lists for per-metric aggregates as the devkit returns them; floats for ``*_k``).
    """
    if not predictions:
        raise ValueError("score_submission got an empty submission; predict at least one agent")
    config = load_config(helper, config_name, lean_offroad)
    results = _cm.compute_metrics(predictions, helper, config)
    return flatten_metrics(results, config.metrics)
