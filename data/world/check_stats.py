"""The statistics and scores of ``data.world.check.check_world``: per-split speed and heading-change
percentiles, and the devkit's physics baselines (and the ground truth) scored overall and per location."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .check_report import (
    MAX_GT_OFFROAD,
    MAX_ORACLE_MISSRATE,
    MIN_ORACLE_MISSRATE,
    PAPER_PHYSICS_ORACLE_MISSRATE_2_1,
    TURN_DEG,
    CheckReport,
    angle_diff,
    listed,
    yaw_of,
)


def percentiles(a: np.ndarray) -> list[float]:
    return [round(float(np.percentile(a, q)), 2) for q in (10, 50, 90)] if len(a) else []


def split_stats(
    helper: Any, tokens: list[str], world: bool, report: CheckReport, split: str
) -> dict[str, Any]:
    nusc = helper.data
    speeds, turns, bad_future, bad_past, vehicles = [], [], [], [], 0
    for tok in tokens:
        inst, samp = tok.split("_")
        fut = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False, just_xy=False)
        if len(fut) != 12:
            bad_future.append(tok)
            continue
        if world and len(helper.get_past_for_agent(inst, samp, 2, in_agent_frame=False)) < 4:
            bad_past.append(tok)
        cur = helper.get_sample_annotation(inst, samp)
        vehicles += "vehicle" in cur["category_name"]
        v = helper.get_velocity_for_agent(inst, samp)
        speeds.append(0.0 if np.isnan(v) else float(v))
        turns.append(math.degrees(angle_diff(yaw_of(fut[-1]["rotation"]), yaw_of(cur["rotation"]))))
    report.add(
        f"split {split}: every agent has 12 future annotations",
        not bad_future,
        listed(bad_future) or f"{len(tokens)} agents",
    )
    if world:
        report.add(
            f"split {split}: every agent has 4 past annotations and is a vehicle",
            not bad_past and vehicles == len(tokens) - len(bad_future),
            listed(bad_past) or "",
        )
    from .build import scene_names

    names = set(scene_names(split))
    scenes = [s for s in nusc.scene if s["name"] in names]
    scene_tokens = {s["token"] for s in scenes}
    agents = sum(
        1
        for inst in nusc.instance
        if nusc.get("sample", nusc.get("sample_annotation", inst["first_annotation_token"])["sample_token"])[
            "scene_token"
        ]
        in scene_tokens
    )
    s_arr, t_arr = np.asarray(speeds), np.abs(np.asarray(turns))
    return {
        "scenes": len(scenes),
        "samples": sum(s["nbr_samples"] for s in scenes),
        "agents": agents,
        "challenge_agents": len(tokens),
        "speed_mps_p10_p50_p90": percentiles(s_arr),
        "speed_mps_mean": round(float(s_arr.mean()), 2) if len(s_arr) else 0,
        "heading_change_6s_deg_p10_p50_p90": percentiles(t_arr),
        "turning_fraction": round(float((t_arr > TURN_DEG).mean()), 4) if len(t_arr) else 0.0,
    }


def devkit_scores(preds: list[dict[str, Any]], helper: Any) -> dict[str, float]:
    from data.devkit_eval import score_submission

    return {
        k: (round(float(v[0]), 4) if isinstance(v, list) else round(float(v), 4))
        for k, v in score_submission(preds, helper).items()
    }


def baseline_scores(
    helper: Any, tokens: list[str], world: bool, report: CheckReport, split: str
) -> dict[str, Any]:
    """Score the ground truth and the devkit's physics baselines on ``tokens``, overall and per location."""
    from nuscenes.eval.prediction.data_classes import Prediction
    from nuscenes.prediction.models.physics import ConstantVelocityHeading, PhysicsOracle

    gt = []
    for tok in tokens:
        inst, samp = tok.split("_")
        fut = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
        gt.append(Prediction(inst, samp, fut[None], np.ones(1)).serialize())
    models = {
        "ground_truth": None,
        "ConstantVelocityHeading": ConstantVelocityHeading(6, helper),
        "PhysicsOracle": PhysicsOracle(6, helper),
    }
    location = [helper.get_map_name_from_sample_token(tok.split("_")[1]) for tok in tokens]
    out: dict[str, Any] = {}
    by_location: dict[str, dict[str, Any]] = {
        loc: {"agents": location.count(loc)} for loc in sorted(set(location))
    }
    for name, model in models.items():
        preds = gt if model is None else [model(tok).serialize() for tok in tokens]
        out[name] = devkit_scores(preds, helper)
        for loc, entry in by_location.items():
            mine = [p for p, pl in zip(preds, location, strict=True) if pl == loc]
            entry[name] = devkit_scores(mine, helper)
    report.baselines_by_location = by_location
    g = out["ground_truth"]
    report.add(f"{split}: ground truth scores minADE 0", g["MinADEK_1"] == 0.0, f"MinADEK_1 {g['MinADEK_1']}")
    if world:
        worst = max(by_location.items(), key=lambda kv: kv[1]["ground_truth"]["OffRoadRate"])
        report.add(
            f"{split}: ground truth OffRoadRate <= {MAX_GT_OFFROAD}",
            g["OffRoadRate"] <= MAX_GT_OFFROAD,
            f"OffRoadRate {g['OffRoadRate']} (highest in {worst[0]}: "
            f"{worst[1]['ground_truth']['OffRoadRate']})",
        )
        miss = out["PhysicsOracle"]["MissRateTopK_2_1"]
        report.add(
            f"{split}: physics oracle MissRateTopK_2_1 in [{MIN_ORACLE_MISSRATE}, {MAX_ORACLE_MISSRATE}] "
            f"(paper nuScenes {PAPER_PHYSICS_ORACLE_MISSRATE_2_1})",
            MIN_ORACLE_MISSRATE <= miss <= MAX_ORACLE_MISSRATE,
            f"{miss}",
        )
    return out

