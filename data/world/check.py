"""Check a nuScenes dataroot with the devkit itself: invariants, statistics, physics baselines.

Works on real nuScenes as well as on an embedded world; the embedded-world-only invariants (exact
500 000 us spacing, 40 samples a scene, OffRoadRate of the ground truth, the physics oracle's
difficulty) apply when ``world.json`` is present.

    report = check_world(Path("worlds/mini"))
    assert report.ok, report.failures
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from data.nuscenes_io import MAP_EXTENTS

from .check_report import (
    MAX_GT_OFFROAD,
    MAX_ORACLE_MISSRATE,
    MIN_ORACLE_MISSRATE,
    PAPER_PHYSICS_ORACLE_MISSRATE_2_1,
    TURN_DEG,
    Check,
    CheckReport,
    listed,
    print_report,
)
from .check_stats import baseline_scores, split_stats
from .map_export import MAP_KEYS

__all__ = [
    "MAX_GT_OFFROAD", "MAX_ORACLE_MISSRATE", "MIN_ORACLE_MISSRATE", "PAPER_PHYSICS_ORACLE_MISSRATE_2_1",
    "REQUIRED_MAP_KEYS", "TURN_DEG", "Check", "CheckReport", "check_world", "detect_version", "print_report",
]
REQUIRED_MAP_KEYS = MAP_KEYS


def detect_version(dataroot: Path) -> str:
    """The only ``v1.0-*`` folder of ``dataroot``; ``ValueError`` naming the candidates otherwise."""
    found = sorted(p.name for p in Path(dataroot).iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    if len(found) != 1:
        raise ValueError(f"{dataroot} holds {found or 'no'} version folders; pass --version")
    return found[0]


def _check_tables(nusc: Any, report: CheckReport, world: bool) -> None:
    """The table invariants: tokens, sample and annotation chains, records, extents."""
    _check_tokens(nusc, report)
    _check_sample_chains(nusc, report, world)
    _check_annotation_chains(nusc, report)
    _check_records(nusc, report)
    _check_extents(nusc, report)


def _check_tokens(nusc: Any, report: CheckReport) -> None:
    bad_tokens = []
    for table in nusc.table_names:
        for rec in getattr(nusc, table):
            tok = rec.get("token")
            if not isinstance(tok, str) or "_" in tok or not tok:
                bad_tokens.append(f"{table}:{tok}")
    report.add(
        "tokens: non-empty strings without '_'",
        not bad_tokens,
        listed(bad_tokens) or f"{sum(len(getattr(nusc, t)) for t in nusc.table_names)} records",
    )


def _check_sample_chains(nusc: Any, report: CheckReport, world: bool) -> None:
    """Sample chains per scene (and, in an embedded world, 40 samples 500 000 us apart)."""
    bad = []
    for scene in nusc.scene:
        chain, tok, prev = [], scene["first_sample_token"], ""
        while tok:
            s = nusc.get("sample", tok)
            if s["prev"] != prev or s["scene_token"] != scene["token"]:
                bad.append(f"{scene['name']}: broken link at {tok}")
                break
            chain.append(s)
            prev, tok = tok, s["next"]
        else:
            if len(chain) != scene["nbr_samples"] or chain[-1]["token"] != scene["last_sample_token"]:
                bad.append(f"{scene['name']}: nbr_samples {scene['nbr_samples']} vs chain {len(chain)}")
            dts = np.diff([s["timestamp"] for s in chain])
            if len(dts) and dts.min() <= 0:
                bad.append(f"{scene['name']}: timestamps not increasing")
            if world and (len(chain) != 40 or np.any(dts != 500_000)):
                bad.append(
                    f"{scene['name']}: {len(chain)} samples, spacing {sorted(set(dts.tolist()))[:3]} us"
                )
    report.add(
        "scenes: sample chains, counts and timestamps", not bad, listed(bad) or f"{len(nusc.scene)} scenes"
    )
    names = [s["name"] for s in nusc.scene]
    report.add("scenes: unique names", len(set(names)) == len(names), f"{len(names)} names")


def _check_annotation_chains(nusc: Any, report: CheckReport) -> None:
    """Annotation chains per instance: links, counts, increasing timestamps, one scene."""
    bad = []
    for inst in nusc.instance:
        chain, tok, prev = [], inst["first_annotation_token"], ""
        while tok:
            a = nusc.get("sample_annotation", tok)
            if a["prev"] != prev or a["instance_token"] != inst["token"]:
                bad.append(f"instance {inst['token']}: broken link at {tok}")
                break
            chain.append(a)
            prev, tok = tok, a["next"]
        else:
            if len(chain) != inst["nbr_annotations"] or chain[-1]["token"] != inst["last_annotation_token"]:
                bad.append(
                    f"instance {inst['token']}: nbr_annotations {inst['nbr_annotations']} vs {len(chain)}"
                )
                continue
            ts = [nusc.get("sample", a["sample_token"])["timestamp"] for a in chain]
            scenes = {nusc.get("sample", a["sample_token"])["scene_token"] for a in chain}
            if np.any(np.diff(ts) <= 0) or len(scenes) != 1:
                bad.append(f"instance {inst['token']}: timestamps or scenes inconsistent")
    report.add(
        "instances: annotation chains and counts", not bad, listed(bad) or f"{len(nusc.instance)} instances"
    )


def _check_records(nusc: Any, report: CheckReport) -> None:
    """Categories, logs, maps, sample data."""
    cats = [
        c["name"]
        for c in nusc.category
        if not any(k in c["name"] for k in ("vehicle", "object", "human", "animal", "movable", "static"))
    ]
    report.add(
        "categories: devkit-colourable names", not cats, listed(cats) or f"{len(nusc.category)} categories"
    )
    map_logs = {t for m in nusc.map for t in m["log_tokens"]}
    bad = [
        lg["logfile"] for lg in nusc.log if lg["token"] not in map_logs or lg["location"] not in MAP_EXTENTS
    ]
    report.add("logs: known locations, each in a map record", not bad, listed(bad) or f"{len(nusc.log)} logs")
    missing = [m["filename"] for m in nusc.map if not (Path(nusc.dataroot) / m["filename"]).exists()]
    report.add("maps: semantic-prior files exist", not missing, listed(missing) or f"{len(nusc.map)} files")
    lidar_missing = [s["token"] for s in nusc.sample if "LIDAR_TOP" not in s["data"]]
    report.add(
        "samples: LIDAR_TOP key frame with ego pose",
        not lidar_missing,
        listed(lidar_missing) or f"{len(nusc.sample)} samples",
    )


def _check_extents(nusc: Any, report: CheckReport) -> None:
    """Every annotation inside its map's hard-coded extent."""
    out = []
    for a in nusc.sample_annotation:
        loc = nusc.get(
            "log", nusc.get("scene", nusc.get("sample", a["sample_token"])["scene_token"])["log_token"]
        )
        w, h = MAP_EXTENTS.get(loc["location"], (0.0, 0.0))
        x, y = a["translation"][:2]
        if not (0.0 <= x < w and 0.0 <= y < h):
            out.append(f"{a['token']} at ({x:.1f}, {y:.1f}) in {loc['location']}")
    report.add(
        "annotations: inside the map extent",
        not out,
        listed(out) or f"{len(nusc.sample_annotation)} annotations",
    )


def _check_maps(dataroot: Path, report: CheckReport) -> dict[str, Any]:
    import shapely
    from nuscenes.map_expansion import arcline_path_utils
    from nuscenes.map_expansion.map_api import NuScenesMap

    maps = {}
    for loc, (w, h) in MAP_EXTENTS.items():
        path = dataroot / "maps" / "expansion" / f"{loc}.json"
        raw = json.loads(path.read_text())
        missing = [k for k in REQUIRED_MAP_KEYS if k not in raw]
        problems = []
        if missing:
            problems.append(f"missing keys {missing}")
        if raw.get("version") != "1.3":
            problems.append(f"version {raw.get('version')!r}")
        if [round(v, 1) for v in raw.get("canvas_edge", [])] != [w, h]:
            problems.append(f"canvas_edge {raw.get('canvas_edge')} != {[w, h]}")
        try:
            m = NuScenesMap(str(dataroot), map_name=loc)
        except Exception as err:  # noqa: BLE001 - report any devkit failure as a failed invariant
            report.add(f"map {loc}: NuScenesMap loads", False, f"{type(err).__name__}: {err}")
            continue
        maps[loc] = m
        for rec in m.lane + m.lane_connector:
            tok = rec["token"]
            if not m.arcline_path_3.get(tok):
                problems.append(f"lane {tok} has no arcline")
                break
            pts = np.asarray(arcline_path_utils.discretize_lane(m.arcline_path_3[tok], 1.0))
            if len(pts) < 2 or not np.all(np.isfinite(pts)):
                problems.append(f"lane {tok} discretises badly")
                break
        lane_tokens = {r["token"] for r in m.lane + m.lane_connector}
        dangling = [
            t for c in m.connectivity.values() for t in c["incoming"] + c["outgoing"] if t not in lane_tokens
        ]
        if dangling:
            problems.append(f"connectivity names unknown lanes ({len(dangling)})")
        invalid = 0
        for da in m.drivable_area:
            for ptok in da["polygon_tokens"]:
                if not shapely.is_valid(m.extract_polygon(ptok)):
                    invalid += 1
        if invalid:
            problems.append(f"{invalid} invalid drivable polygons")
        xs = [n["x"] for n in m.node]
        ys = [n["y"] for n in m.node]
        if xs and not (min(xs) >= 0 and max(xs) < w and min(ys) >= 0 and max(ys) < h):
            problems.append("nodes outside the map extent")
        counts = (
            f"{len(m.lane)} lanes, {len(m.lane_connector)} connectors, {len(m.drivable_area)} drivable, "
            f"{len(m.ped_crossing)} crossings, {len(m.walkway)} walkways"
        )
        report.add(
            f"map {loc}: loads, arclines, connectivity, valid drivable area",
            not problems,
            "; ".join(problems) or counts,
        )
    return maps


def _check_splits(root: Path, version: str, helper: Any, report: CheckReport,
                  say: Callable[[str], None]) -> dict[str, list[str]] | None:
    """Each challenge split's agents annotated at their samples, and its statistics; returns the known
    agents of each split, ``None`` when ``prediction_scenes.json`` is missing."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    splits = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "train_val", "val")
    tokens_by_split: dict[str, list[str]] = {}
    for split in splits:
        try:
            toks = get_prediction_challenge_split(split, dataroot=str(root))
        except FileNotFoundError as err:
            report.add("prediction_scenes.json exists", False, str(err))
            return None
        unknown = [t for t in toks if tuple(t.split("_")[::-1]) not in helper.inst_sample_to_ann]
        report.add(
            f"split {split}: agents are annotated at their samples in this version",
            not unknown,
            listed(unknown) or f"{len(toks)} agents",
        )
        tokens_by_split[split] = [t for t in toks if t not in unknown]
        say(f"statistics for {split} ({len(toks)} agents)")
        known = tokens_by_split[split]
        report.splits[split] = split_stats(helper, known, report.embedded_world, report, split)
    return tokens_by_split


def check_world(
    dataroot: Path | str,
    version: str | None = None,
    max_agents: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> CheckReport:
    """Load ``dataroot`` with the devkit, check its invariants, gather statistics, score the baselines.

    :param dataroot: a nuScenes dataroot (embedded world or real nuScenes).
    :param version: version folder; default the only ``v1.0-*`` folder.
    :param max_agents: score the baselines on at most this many (evenly spaced) val agents.
    :return: the report; ``report.ok`` is False when any invariant fails (or the devkit cannot load it).
    """
    from data.nuscenes_io import DatarootError, default_splits, open_nuscenes

    say = progress or (lambda _m: None)
    root = Path(dataroot).expanduser().resolve()
    world = (root / "world.json").exists()
    try:
        version = version or detect_version(root)
    except (ValueError, FileNotFoundError) as err:
        report = CheckReport(str(root), version or "?", world)
        report.add("dataroot has a version folder", False, str(err))
        return report
    report = CheckReport(str(root), version, world)
    say(f"loading {root} ({version}) with the devkit")
    try:
        nusc, helper = open_nuscenes(root, version)
    except (DatarootError, AssertionError, KeyError, IndexError, ValueError) as err:
        report.add("devkit loads NuScenes and PredictHelper", False, f"{type(err).__name__}: {err}")
        return report
    report.add("devkit loads NuScenes and PredictHelper", True, f"{len(nusc.scene)} scenes")
    say("checking tables")
    _check_tables(nusc, report, world)
    say("checking maps")
    _check_maps(root, report)
    tokens_by_split = _check_splits(root, version, helper, report, say)
    if tokens_by_split is None:
        return report
    eval_split = default_splits(version)[1]
    report.eval_split = eval_split
    tokens = tokens_by_split.get(eval_split, [])
    if max_agents is not None and len(tokens) > max_agents:
        tokens = [tokens[i] for i in np.linspace(0, len(tokens) - 1, max_agents).round().astype(int)]
    if not report.add(f"{eval_split}: has challenge agents to score", bool(tokens), f"{len(tokens)} agents"):
        return report
    say(f"scoring baselines on {eval_split} ({len(tokens)} agents)")
    report.baselines = baseline_scores(helper, tokens, world, report, eval_split)
    return report

