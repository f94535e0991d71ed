"""Simulated tracks -> nuScenes tables: scenes of 40 key frames around one ego vehicle.

Each scene follows one SUMO car for 20 s (40 samples exactly 500 000 us apart) and annotates every
agent whose box centre is within ``radius`` metres of the ego at that key frame. One LIDAR_TOP
key-frame ``sample_data`` and one ``ego_pose`` are written per sample; instances are per scene, as in
nuScenes. The prediction-challenge agents are vehicles (car, truck, bus) with 4 past and 12 future
consecutive annotations that are neither parked nor stationary.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from data.nuscenes_io import NUSCENES_TABLES

from .sumo_city import VTYPES, Tracks
from .tokens import TokenFactory

SAMPLES_PER_SCENE = 40
SAMPLE_US = 500_000
PAST, FUTURE = 4, 12
CHALLENGE_TYPES = ("car", "car2", "truck", "bus")
EGO_TYPES = ("car", "car2")
MOVING_MPS = 3.0  # a vehicle faster than this counts as moving traffic when scenes are chosen
MIN_CHALLENGE_PATH_M = 2.0  # an agent that moves less over its 8 s window is stationary
BASE_TIMESTAMP_US = 1_533_000_000_000_000

ATTRIBUTES = (
    "vehicle.moving",
    "vehicle.stopped",
    "vehicle.parked",
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
)
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
CATEGORY_DESCRIPTIONS = {
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.bus.rigid": "Rigid bus.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds.",
    "human.pedestrian.adult": "Adult subcategory.",
}


@dataclass(frozen=True)
class SceneSpec:
    """Where a scene comes from: the city run, the ego agent and the first SUMO step."""

    name: str
    split: str
    location: str
    ego: int
    start_step: int


def quaternion(yaw: float) -> list[float]:
    """[w, x, y, z] of a rotation by ``yaw`` about z."""
    return [round(math.cos(yaw / 2.0), 8), 0.0, 0.0, round(math.sin(yaw / 2.0), 8)]


def agent_spans(tracks: Tracks) -> tuple[np.ndarray, np.ndarray]:
    """First and last step of each agent (tracks are contiguous per agent): two int arrays [n_agents]."""
    n = len(tracks.agent_ids)
    first = np.full(n, np.iinfo(np.int32).max, np.int64)
    last = np.full(n, -1, np.int64)
    np.minimum.at(first, tracks.agent, tracks.step)
    np.maximum.at(last, tracks.agent, tracks.step)
    return first, last


def select_egos(
    tracks: Tracks, location: str, count: int, warmup_step: int, radius: float, rng: random.Random
) -> list[tuple[int, int]]:
    """``count`` (ego agent, start step) pairs: moving cars tracked for 20 s, spread in time and space.

    Two scenes overlapping in time start at least ``2 * radius`` apart, so they see different traffic;
    a city too sparse for that gets ``radius``, then no spacing (distinct egos still). ``RuntimeError``
    only when there are fewer ego cars than scenes. The pairs come in a seeded random order, so no
    split is given the busiest or the emptiest windows.
    """
    first, last = agent_spans(tracks)
    slices = tracks.step_slices()
    max_speed = np.zeros(len(tracks.agent_ids), np.float32)
    np.maximum.at(max_speed, tracks.agent, tracks.speed)
    candidates = [
        a
        for a, t in enumerate(tracks.agent_types)
        if t in EGO_TYPES
        and last[a] - max(first[a], warmup_step) + 1 >= SAMPLES_PER_SCENE
        and max_speed[a] > 3.0
    ]
    rng.shuffle(candidates)
    vehicle = np.asarray([t in CHALLENGE_TYPES for t in tracks.agent_types], bool)
    # Draw a window per candidate, then prefer the busiest ones: the most distinct vehicles seen moving
    # within the radius at the window's possible challenge samples. A prediction benchmark wants
    # traffic in view, as nuScenes' scenes have, and many different vehicles rather than one queue.
    scored = []
    # Score a sample of the candidates (enough for any preset); all of them if the spacing rule below
    # cannot be met from the sample.
    for order, a in enumerate(candidates):
        if order == max(8 * count, 64) and _pick(scored, count, 2 * radius) is not None:
            break
        lo, hi = max(int(first[a]), warmup_step), int(last[a]) - SAMPLES_PER_SCENE + 1
        start = rng.randint(lo, hi)
        r0, r1 = int(slices[start]), int(slices[start + 1])
        row = r0 + int(np.searchsorted(tracks.agent[r0:r1], a))
        seen: set[int] = set()
        for step in range(start + PAST, start + SAMPLES_PER_SCENE - FUTURE, 4):
            m0, m1 = int(slices[step]), int(slices[step + 1])
            mrow = m0 + int(np.searchsorted(tracks.agent[m0:m1], a))
            d = np.hypot(tracks.x[m0:m1] - tracks.x[mrow], tracks.y[m0:m1] - tracks.y[mrow])
            near = (d <= radius) & vehicle[tracks.agent[m0:m1]] & (tracks.speed[m0:m1] > MOVING_MPS)
            seen.update(tracks.agent[m0:m1][near].tolist())
        seen.discard(a)
        scored.append((-len(seen), order, a, start, float(tracks.x[row]), float(tracks.y[row])))
    # Scenes overlapping in time start 2 * radius apart; where a sparse city cannot give that many,
    # the spacing is relaxed step by step (deterministically) before giving up.
    for spacing in (2 * radius, radius, 0.0):
        chosen = _pick(scored, count, spacing)
        if chosen is not None:
            rng.shuffle(chosen)  # busiest first otherwise: the last split (val) would get the emptiest
            return chosen
    raise RuntimeError(
        f"{location}: only {len(scored)} of {count} ego windows found; the simulation is too "
        "short or too sparse for this preset (raise min_sim_s or the vehicle rate)"
    )


def _pick(
    scored: list[tuple[int, int, int, int, float, float]], count: int, spacing: float
) -> list[tuple[int, int]] | None:
    """``count`` (ego, start) pairs, busiest first, with windows overlapping in time ``spacing`` apart."""
    chosen: list[tuple[int, int, float, float]] = []
    for _busy, _order, a, start, x, y in sorted(scored):
        if len(chosen) == count:
            break
        if any(
            abs(start - s) < SAMPLES_PER_SCENE and math.hypot(x - cx, y - cy) < spacing
            for _, s, cx, cy in chosen
        ):
            continue
        chosen.append((a, start, x, y))
    return [(a, s) for a, s, _, _ in chosen] if len(chosen) == count else None


@dataclass
class Tables:
    """The 13 nuScenes tables plus the prediction-challenge lists being accumulated."""

    tokens: TokenFactory
    category: list[dict[str, Any]] = field(default_factory=list)
    attribute: list[dict[str, Any]] = field(default_factory=list)
    visibility: list[dict[str, Any]] = field(default_factory=list)
    instance: list[dict[str, Any]] = field(default_factory=list)
    sensor: list[dict[str, Any]] = field(default_factory=list)
    calibrated_sensor: list[dict[str, Any]] = field(default_factory=list)
    ego_pose: list[dict[str, Any]] = field(default_factory=list)
    log: list[dict[str, Any]] = field(default_factory=list)
    scene: list[dict[str, Any]] = field(default_factory=list)
    sample: list[dict[str, Any]] = field(default_factory=list)
    sample_data: list[dict[str, Any]] = field(default_factory=list)
    sample_annotation: list[dict[str, Any]] = field(default_factory=list)
    map: list[dict[str, Any]] = field(default_factory=list)
    prediction_scenes: dict[str, list[str]] = field(default_factory=dict)

    TABLES = NUSCENES_TABLES

    def __post_init__(self) -> None:
        t = self.tokens
        self.category_token = {}
        for name, desc in CATEGORY_DESCRIPTIONS.items():
            self.category_token[name] = t.token("category", name)
            self.category.append({"token": self.category_token[name], "name": name, "description": desc})
        self.attribute_token = {name: t.token("attribute", name) for name in ATTRIBUTES}
        self.attribute = [
            {"token": self.attribute_token[n], "name": n, "description": n.replace(".", ": ")}
            for n in ATTRIBUTES
        ]
        self.visibility = [
            {"token": tok, "level": level, "description": desc} for tok, level, desc in VISIBILITY
        ]
        self.sensor_token = t.token("sensor", "LIDAR_TOP")
        self.sensor = [{"token": self.sensor_token, "channel": "LIDAR_TOP", "modality": "lidar"}]
        self.calib_token = t.token("calibrated_sensor", "LIDAR_TOP")
        self.calibrated_sensor = [
            {
                "token": self.calib_token,
                "sensor_token": self.sensor_token,
                "translation": [0.943713, 0.0, 1.84023],
                "rotation": [
                    0.7077955119163518,
                    -0.006492242056004365,
                    0.010646214713995808,
                    -0.7063073142877817,
                ],
                "camera_intrinsic": [],
            }
        ]

    def add_log(self, location: str, map_token: str, seed: int) -> str:
        tok = self.tokens.token("log", location)
        self.log.append(
            {
                "token": tok,
                "logfile": f"sumo-{location}-seed{seed}",
                "vehicle": "sumo-ego",
                "date_captured": "2018-08-01",
                "location": location,
            }
        )
        self.map.append(
            {
                "token": map_token,
                "log_tokens": [tok],
                "category": "semantic_prior",
                "filename": f"maps/{map_token}.png",
            }
        )
        return tok

    def as_json(self) -> dict[str, list[dict[str, Any]]]:
        return {name: getattr(self, name) for name in self.TABLES}


def _attribute(kind: str, speed: float, parked: bool) -> str:
    if kind == "ped":
        return "pedestrian.moving" if speed > 0.2 else "pedestrian.standing"
    if kind == "bike":
        return "cycle.with_rider"
    if parked:
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0.5 else "vehicle.stopped"


def _visibility(dist: float) -> str:
    return "4" if dist < 20.0 else "3" if dist < 35.0 else "2" if dist < 50.0 else "1"


def _add_sample(tables: Tables, spec: SceneSpec, k: int, ts: int, ego: tuple[float, float, float],
                sample_toks: list[str]) -> None:
    """The ``sample``, ``ego_pose`` and LIDAR_TOP ``sample_data`` records of sample ``k``."""
    t = tables.tokens
    ex, ey, eyaw = ego
    last = k + 1 == SAMPLES_PER_SCENE
    tables.sample.append({
        "token": sample_toks[k], "timestamp": ts, "prev": sample_toks[k - 1] if k else "",
        "next": "" if last else sample_toks[k + 1], "scene_token": t.token("scene", spec.name)})
    ego_tok = t.token("ego_pose", spec.name, k)
    tables.ego_pose.append({"token": ego_tok, "timestamp": ts, "rotation": quaternion(eyaw),
                            "translation": [round(ex, 3), round(ey, 3), 0.0]})
    tables.sample_data.append({
        "token": t.token("sample_data", spec.name, k), "sample_token": sample_toks[k],
        "ego_pose_token": ego_tok, "calibrated_sensor_token": tables.calib_token, "timestamp": ts,
        "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
        "filename": f"samples/LIDAR_TOP/{spec.name}__LIDAR_TOP__{ts}.pcd.bin",
        "prev": t.token("sample_data", spec.name, k - 1) if k else "",
        "next": "" if last else t.token("sample_data", spec.name, k + 1)})


Seen = dict[int, list[tuple[int, int]]]  # agent -> [(sample k, track row)]


def _add_samples(tables: Tables, spec: SceneSpec, tracks: Tracks, t0: int, radius: float,
                 sample_toks: list[str]) -> tuple[list[tuple[float, float]], Seen]:
    """Every sample of the scene; returns the ego's positions and agent -> [(sample k, track row)] of the
    agents within ``radius`` of the ego."""
    slices = tracks.step_slices()
    ego_xy: list[tuple[float, float]] = []
    seen: Seen = {}
    for k in range(SAMPLES_PER_SCENE):
        s = spec.start_step + k
        r0, r1 = int(slices[s]), int(slices[s + 1])
        agents = tracks.agent[r0:r1]
        e = r0 + int(np.searchsorted(agents, spec.ego))
        if e >= r1 or tracks.agent[e] != spec.ego:
            raise RuntimeError(f"ego {tracks.agent_ids[spec.ego]} missing at step {s}")
        ex, ey, eyaw = float(tracks.x[e]), float(tracks.y[e]), float(tracks.yaw[e])
        ego_xy.append((ex, ey))
        _add_sample(tables, spec, k, t0 + k * SAMPLE_US, (ex, ey, eyaw), sample_toks)
        d = np.hypot(tracks.x[r0:r1] - ex, tracks.y[r0:r1] - ey)
        for j in np.nonzero((d <= radius) & (agents != spec.ego))[0].tolist():
            seen.setdefault(int(agents[j]), []).append((k, r0 + j))
    return ego_xy, seen


def _add_instance(tables: Tables, spec: SceneSpec, tracks: Tracks, a: int, obs: list[tuple[int, int]],
                  ego_xy: list[tuple[float, float]], sample_toks: list[str], parked: np.ndarray) -> str:
    """Agent ``a``'s annotations at its samples ``obs`` and its ``instance`` record; returns its token."""
    t = tables.tokens
    kind = tracks.agent_types[a]
    category, _vc, length, width, height = VTYPES[kind][:5]
    inst_tok = t.token("instance", spec.name, tracks.agent_ids[a])
    ann_toks = [t.token("ann", spec.name, tracks.agent_ids[a], k) for k, _ in obs]
    for i, (k, row) in enumerate(obs):
        x, y, yaw, v = (float(tracks.x[row]), float(tracks.y[row]), float(tracks.yaw[row]),
                        float(tracks.speed[row]))
        dist = math.hypot(x - ego_xy[k][0], y - ego_xy[k][1])
        tables.sample_annotation.append({
            "token": ann_toks[i], "sample_token": sample_toks[k], "instance_token": inst_tok,
            "visibility_token": _visibility(dist),
            "attribute_tokens": [tables.attribute_token[_attribute(kind, v, bool(parked[row]))]],
            "translation": [round(x, 3), round(y, 3), round(height / 2.0, 3)],
            "size": [width, length, height], "rotation": quaternion(yaw),
            "prev": ann_toks[i - 1] if i else "", "next": ann_toks[i + 1] if i + 1 < len(obs) else "",
            "num_lidar_pts": int(max(1.0, 4000.0 * length * height / (1.0 + dist * dist))),
            "num_radar_pts": int(max(0.0, 12.0 - dist / 5.0)) if kind != "ped" else 0})
    tables.instance.append({
        "token": inst_tok, "category_token": tables.category_token[category], "nbr_annotations": len(obs),
        "first_annotation_token": ann_toks[0], "last_annotation_token": ann_toks[-1]})
    return inst_tok


def _challenge_pairs(tracks: Tracks, obs: list[tuple[int, int]], parked: np.ndarray, inst_tok: str,
                     sample_toks: list[str]) -> list[tuple[int, str]]:
    """(sample k, ``instance_sample`` token) of every sample of ``obs`` with the full past and future in
    consecutive samples, not parked, and a path of at least ``MIN_CHALLENGE_PATH_M`` over the window."""
    ks = [k for k, _ in obs]
    rows = [r for _, r in obs]
    out = []
    for i in range(PAST, len(obs) - FUTURE):
        if ks[i + FUTURE] - ks[i - PAST] != PAST + FUTURE or bool(parked[rows[i]]):
            continue
        window = rows[i - PAST : i + FUTURE + 1]
        path = float(np.hypot(np.diff(tracks.x[window]), np.diff(tracks.y[window])).sum())
        if path >= MIN_CHALLENGE_PATH_M:
            out.append((ks[i], f"{inst_tok}_{sample_toks[ks[i]]}"))
    return out


def add_scene(
    tables: Tables,
    spec: SceneSpec,
    tracks: Tracks,
    log_token: str,
    scene_index: int,
    radius: float,
    parked: np.ndarray,
) -> int:
    """Append one scene's records; returns the number of challenge agents (instance-sample pairs) it adds.

    ``parked`` [N rows of ``tracks``] bool: the vehicle stands in a parking bay at that row; it gets the
    ``vehicle.parked`` attribute there and never enters the challenge at those samples.
    """
    t = tables.tokens
    sample_toks = [t.token("sample", spec.name, k) for k in range(SAMPLES_PER_SCENE)]
    t0 = BASE_TIMESTAMP_US + scene_index * 60_000_000
    ego_xy, seen = _add_samples(tables, spec, tracks, t0, radius, sample_toks)
    tables.scene.append({
        "token": t.token("scene", spec.name), "log_token": log_token, "nbr_samples": SAMPLES_PER_SCENE,
        "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1], "name": spec.name,
        "description": f"SUMO {spec.location}, ego {tracks.agent_ids[spec.ego]}, "
        f"t={spec.start_step * 0.5:.1f}s"})
    challenge: list[tuple[int, str]] = []
    for a in sorted(seen):
        inst_tok = _add_instance(tables, spec, tracks, a, seen[a], ego_xy, sample_toks, parked)
        if tracks.agent_types[a] in CHALLENGE_TYPES:
            challenge += _challenge_pairs(tracks, seen[a], parked, inst_tok, sample_toks)
    challenge.sort()
    tables.prediction_scenes[spec.name] = [c for _, c in challenge]
    return len(challenge)
