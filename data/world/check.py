"""Check a nuScenes dataroot with the devkit itself: invariants, statistics, physics baselines.

Works on real nuScenes as well as on an embedded world; the embedded-world-only invariants (exact
500 000 us spacing, 40 samples a scene, OffRoadRate of the ground truth, the physics oracle's
difficulty) apply when ``world.json`` is present.

    report = check_world(Path("worlds/mini"))
    assert report.ok, report.failures
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from data.nuscenes_io import MAP_EXTENTS

from .map_export import MAP_KEYS

REQUIRED_MAP_KEYS = MAP_KEYS
PAPER_PHYSICS_ORACLE_MISSRATE_2_1 = 0.88  # nuScenes val, as reported in the paper
MIN_ORACLE_MISSRATE = 0.5
MAX_ORACLE_MISSRATE = 0.95  # above it almost nothing in the world follows simple physics
MAX_GT_OFFROAD = 0.01
TURN_DEG = 30.0


@dataclass
class Check:
    """One invariant: its name, whether it holds, and a short detail (counts or the first offenders)."""

    name: str
    ok: bool
    detail: str = ""


@dataclass
class CheckReport:
    """Outcome of ``check_world``; ``ok`` is True when every invariant holds."""

    dataroot: str
    version: str
    embedded_world: bool
    checks: list[Check] = field(default_factory=list)
    splits: dict[str, dict[str, Any]] = field(default_factory=dict)
    baselines: dict[str, dict[str, Any]] = field(default_factory=dict)
    # map location -> {"agents": n, model name -> metrics} on the eval split's agents of that location
    baselines_by_location: dict[str, dict[str, Any]] = field(default_factory=dict)
    eval_split: str = ""

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> list[str]:
        return [f"{c.name}: {c.detail}" for c in self.checks if not c.ok]

    def add(self, name: str, ok: bool, detail: str = "") -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        return bool(ok)

    def to_dict(self) -> dict[str, Any]:
        return {
            "dataroot": self.dataroot,
            "version": self.version,
            "embedded_world": self.embedded_world,
            "ok": self.ok,
            "checks": [c.__dict__ for c in self.checks],
            "splits": self.splits,
            "baselines": self.baselines,
            "baselines_by_location": self.baselines_by_location,
            "eval_split": self.eval_split,
        }


def _yaw(q: list[float]) -> float:
    w, _x, _y, z = q
    return 2.0 * math.atan2(z, w)


def _angle_diff(a: float, b: float) -> float:
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def _first(items: list[str], n: int = 3) -> str:
    return ", ".join(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")


def detect_version(dataroot: Path) -> str:
    """The only ``v1.0-*`` folder of ``dataroot``; ``ValueError`` naming the candidates otherwise."""
    found = sorted(p.name for p in Path(dataroot).iterdir() if p.is_dir() and p.name.startswith("v1.0"))
    if len(found) != 1:
        raise ValueError(f"{dataroot} holds {found or 'no'} version folders; pass --version")
    return found[0]


def _check_tables(nusc: Any, report: CheckReport, world: bool) -> None:
    bad_tokens = []
    for table in nusc.table_names:
        for rec in getattr(nusc, table):
            tok = rec.get("token")
            if not isinstance(tok, str) or "_" in tok or not tok:
                bad_tokens.append(f"{table}:{tok}")
    report.add(
        "tokens: non-empty strings without '_'",
        not bad_tokens,
        _first(bad_tokens) or f"{sum(len(getattr(nusc, t)) for t in nusc.table_names)} records",
    )

    # Sample chains per scene.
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
        "scenes: sample chains, counts and timestamps", not bad, _first(bad) or f"{len(nusc.scene)} scenes"
    )
    names = [s["name"] for s in nusc.scene]
    report.add("scenes: unique names", len(set(names)) == len(names), f"{len(names)} names")

    # Annotation chains per instance.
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
        "instances: annotation chains and counts", not bad, _first(bad) or f"{len(nusc.instance)} instances"
    )

    # Categories, logs, maps, sample data.
    cats = [
        c["name"]
        for c in nusc.category
        if not any(k in c["name"] for k in ("vehicle", "object", "human", "animal", "movable", "static"))
    ]
    report.add(
        "categories: devkit-colourable names", not cats, _first(cats) or f"{len(nusc.category)} categories"
    )
    map_logs = {t for m in nusc.map for t in m["log_tokens"]}
    bad = [
        lg["logfile"] for lg in nusc.log if lg["token"] not in map_logs or lg["location"] not in MAP_EXTENTS
    ]
    report.add("logs: known locations, each in a map record", not bad, _first(bad) or f"{len(nusc.log)} logs")
    missing = [m["filename"] for m in nusc.map if not (Path(nusc.dataroot) / m["filename"]).exists()]
    report.add("maps: semantic-prior files exist", not missing, _first(missing) or f"{len(nusc.map)} files")
    lidar_missing = [s["token"] for s in nusc.sample if "LIDAR_TOP" not in s["data"]]
    report.add(
        "samples: LIDAR_TOP key frame with ego pose",
        not lidar_missing,
        _first(lidar_missing) or f"{len(nusc.sample)} samples",
    )

    # Extents: every annotation inside its map's hard-coded extent.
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
        _first(out) or f"{len(nusc.sample_annotation)} annotations",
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


def _percentiles(a: np.ndarray) -> list[float]:
    return [round(float(np.percentile(a, q)), 2) for q in (10, 50, 90)] if len(a) else []


def _split_stats(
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
        turns.append(math.degrees(_angle_diff(_yaw(fut[-1]["rotation"]), _yaw(cur["rotation"]))))
    report.add(
        f"split {split}: every agent has 12 future annotations",
        not bad_future,
        _first(bad_future) or f"{len(tokens)} agents",
    )
    if world:
        report.add(
            f"split {split}: every agent has 4 past annotations and is a vehicle",
            not bad_past and vehicles == len(tokens) - len(bad_future),
            _first(bad_past) or "",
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
        "speed_mps_p10_p50_p90": _percentiles(s_arr),
        "speed_mps_mean": round(float(s_arr.mean()), 2) if len(s_arr) else 0,
        "heading_change_6s_deg_p10_p50_p90": _percentiles(t_arr),
        "turning_fraction": round(float((t_arr > TURN_DEG).mean()), 4) if len(t_arr) else 0.0,
    }


def _metrics(preds: list[dict[str, Any]], helper: Any) -> dict[str, float]:
    from data.devkit_eval import score_submission

    return {
        k: (round(float(v[0]), 4) if isinstance(v, list) else round(float(v), 4))
        for k, v in score_submission(preds, helper).items()
    }


def _baselines(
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
        out[name] = _metrics(preds, helper)
        for loc, entry in by_location.items():
            entry[name] = _metrics([p for p, pl in zip(preds, location, strict=True) if pl == loc], helper)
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
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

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

    splits = ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "train_val", "val")
    tokens_by_split: dict[str, list[str]] = {}
    for split in splits:
        try:
            toks = get_prediction_challenge_split(split, dataroot=str(root))
        except FileNotFoundError as err:
            report.add("prediction_scenes.json exists", False, str(err))
            return report
        unknown = [t for t in toks if tuple(t.split("_")[::-1]) not in helper.inst_sample_to_ann]
        report.add(
            f"split {split}: agents are annotated at their samples in this version",
            not unknown,
            _first(unknown) or f"{len(toks)} agents",
        )
        tokens_by_split[split] = [t for t in toks if t not in unknown]
        say(f"statistics for {split} ({len(toks)} agents)")
        report.splits[split] = _split_stats(helper, tokens_by_split[split], world, report, split)
    eval_split = default_splits(version)[1]
    report.eval_split = eval_split
    tokens = tokens_by_split.get(eval_split, [])
    if max_agents is not None and len(tokens) > max_agents:
        tokens = [tokens[i] for i in np.linspace(0, len(tokens) - 1, max_agents).round().astype(int)]
    if not report.add(f"{eval_split}: has challenge agents to score", bool(tokens), f"{len(tokens)} agents"):
        return report
    say(f"scoring baselines on {eval_split} ({len(tokens)} agents)")
    report.baselines = _baselines(helper, tokens, world, report, eval_split)
    return report


def print_report(report: CheckReport, console: Any) -> None:
    """Rich tables: invariants, per-split statistics, baseline metrics."""
    from rich.table import Table

    t = Table(title=f"check {report.dataroot} ({report.version})")
    t.add_column("invariant")
    t.add_column("ok")
    t.add_column("detail", overflow="fold")
    for c in report.checks:
        t.add_row(c.name, "[green]yes[/green]" if c.ok else "[red]NO[/red]", c.detail)
    console.print(t)
    if report.splits:
        s = Table(title="splits")
        for col in (
            "split",
            "scenes",
            "samples",
            "agents",
            "challenge agents",
            "speed m/s p10/p50/p90",
            "|heading change 6 s| deg p10/p50/p90",
            "turning (>30 deg)",
        ):
            s.add_column(col, overflow="fold")
        for name, st in report.splits.items():
            s.add_row(
                name,
                str(st["scenes"]),
                str(st["samples"]),
                str(st["agents"]),
                str(st["challenge_agents"]),
                "/".join(map(str, st["speed_mps_p10_p50_p90"])),
                "/".join(map(str, st["heading_change_6s_deg_p10_p50_p90"])),
                f"{st['turning_fraction']:.1%}",
            )
        console.print(s)
    if report.baselines:
        b = Table(title=f"devkit baselines on {report.eval_split} (predict_2020_icra, lean OffRoadRate)")
        keys = ("MinADEK_1", "MinFDEK_1", "MissRateTopK_2_1", "OffRoadRate")
        b.add_column("model")
        for k in keys:
            b.add_column(k)
        for name, m in report.baselines.items():
            b.add_row(name, *(f"{m[k]:.3f}" for k in keys))
        console.print(b)
        if len(report.baselines_by_location) > 1:
            c = Table(title=f"per map location on {report.eval_split}")
            for col in ("location", "agents", "ground truth OffRoadRate", "PhysicsOracle MissRateTopK_2_1"):
                c.add_column(col)
            for loc, entry in report.baselines_by_location.items():
                c.add_row(
                    loc,
                    str(entry["agents"]),
                    f"{entry['ground_truth']['OffRoadRate']:.3f}",
                    f"{entry['PhysicsOracle']['MissRateTopK_2_1']:.3f}",
                )
            console.print(c)
        console.print(
            f"physics oracle MissRateTopK_2_1: {report.baselines['PhysicsOracle']['MissRateTopK_2_1']:.3f} "
            f"(paper, real nuScenes val: {PAPER_PHYSICS_ORACLE_MISSRATE_2_1})"
        )
    console.print(
        "[green]all invariants hold[/green]"
        if report.ok
        else f"[red]{len(report.failures)} invariant(s) failed[/red]"
    )
