"""Build an embedded world: four SUMO cities written as a nuScenes dataroot the devkit loads unchanged.

    from data.world.build import build_world
    info = build_world(Path("worlds/mini"), preset="mini", seed=0)

The dataroot is written into a temporary sibling folder and renamed into place at the end, so a
failure never leaves a half-written world at ``out``. Same arguments -> byte-identical JSON files.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely
from shapely.ops import unary_union

from .map_export import export_map, render_prior
from .network import generate_network, sumo_binary, sumo_version
from .presets import CITIES, LOCATIONS, MAP_EXTENTS, MAP_TOKENS, WorldPreset, get_preset
from .scenes import SAMPLES_PER_SCENE, SceneSpec, Tables, add_scene, select_egos
from .sumo_city import STEP_S, longest_vehicles, run_sumo, write_demand
from .tokens import TokenFactory

WORLD_FORMAT = "parallelnet-world/1"
# Scenes that may run at the same time in one city (they must start 2 * radius apart): sets the sim length.
CONCURRENT_SCENES = 6.0


class WorldExistsError(FileExistsError):
    """``out`` exists and is not empty (and ``force`` was not given)."""


def scene_names(split: str) -> list[str]:
    """The devkit's real scene names for a challenge split (``mini_train``, ``train``, ``train_val``, ...)."""
    from nuscenes.eval.prediction.splits import NUM_IN_TRAIN_VAL
    from nuscenes.utils.splits import create_splits_scenes

    scenes = create_splits_scenes()
    if split == "train":
        return list(scenes["train"][NUM_IN_TRAIN_VAL:])
    if split == "train_val":
        return list(scenes["train"][:NUM_IN_TRAIN_VAL])
    if split not in scenes:
        raise ValueError(f"unknown split {split!r}")
    return list(scenes[split])


def _write_json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as fh:
        json.dump(obj, fh, separators=(",", ":"))


def _allocate(preset_scenes: dict[str, int], seed: int) -> list[tuple[str, str, str]]:
    """(scene name, split, location) for every scene, cities interleaved so each split covers all four."""
    out = []
    rng = random.Random(f"{seed}/allocate")
    for split, n in preset_scenes.items():
        names = scene_names(split)
        if n > len(names):
            raise ValueError(f"split {split} has only {len(names)} scene names, the preset asks for {n}")
        order = list(LOCATIONS)
        rng.shuffle(order)
        out += [(name, split, order[i % len(order)]) for i, name in enumerate(names[:n])]
    return out


def parked_rows(tracks: Any, parking_ids: set[str], bays: list[Any]) -> np.ndarray:
    """[N rows] bool: a parking vehicle standing (speed < 0.05 m/s) with its box centre in a bay."""
    out = np.zeros(len(tracks.step), bool)
    if not bays or not parking_ids:
        return out
    is_parker = np.asarray([key.split("#")[0] in parking_ids for key in tracks.agent_ids], bool)
    cand = np.nonzero(is_parker[tracks.agent] & (tracks.speed < 0.05))[0]
    if len(cand):
        out[cand] = shapely.contains_xy(unary_union(bays).buffer(0.3), tracks.x[cand], tracks.y[cand])
    return out


def _remove_stale_builds(out: Path) -> None:
    """Delete temporary build folders of ``out`` left by builds that were killed (their process is gone)."""
    for stale in out.parent.glob(f".{out.name}.building-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid():
            try:
                os.kill(int(pid), 0)
            except ProcessLookupError:
                shutil.rmtree(stale, ignore_errors=True)
            except PermissionError:
                pass


@contextlib.contextmanager
def _terminate_as_exception() -> Iterator[None]:
    """Turn SIGTERM into an exception while building, so the temporary folder is cleaned up."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def build_world(
    out: Path,
    preset: str = "small",
    seed: int = 0,
    force: bool = False,
    radius: float = 60.0,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Write a complete nuScenes dataroot at ``out`` (atomically) and return the ``world.json`` content.

    :param out: target folder; must be absent or empty unless ``force``.
    :param preset: ``mini`` (v1.0-mini), ``small`` or ``full`` (v1.0-trainval).
    :param seed: seeds netgenerate, the demand, SUMO and the token hash.
    :param force: replace an existing non-empty ``out``.
    :param radius: annotate agents within this many metres of the ego.
    :param progress: optional callback receiving one-line status messages.
    """
    cfg = get_preset(preset)
    out = Path(out).absolute()
    if radius <= 0:
        raise ValueError(f"radius must be positive, got {radius}")
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not force:
        raise WorldExistsError(
            f"{out} exists and is not empty; pass --force (force=True) to replace it, or choose another --out"
        )
    for binary in ("netgenerate", "netconvert", "sumo"):
        sumo_binary(binary)
    say = progress or (lambda _msg: None)
    out.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_builds(out)
    tmp = out.parent / f".{out.name}.building-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    timings: dict[str, float] = {}
    with _terminate_as_exception():
        try:
            info = _build_into(tmp, cfg, seed, radius, say, timings)
            if out.exists():
                trash = out.parent / f".{out.name}.old-{os.getpid()}"
                out.rename(trash)
                tmp.rename(out)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                tmp.rename(out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    info["_timings_s"] = timings  # not written to world.json (which must be byte-identical across runs)
    return info


def _simulate(location: str, n_scenes: int, cfg: WorldPreset, seed: int, wdir: Path,
              say: Callable[[str], None], timings: dict[str, float],
              ) -> tuple[Any, float, set[str], list, Any]:
    """Generate one city's network and demand and run SUMO long enough for ``n_scenes`` scenes.

    :return: (city network, simulated seconds, ids of the parking vehicles, parking bays, tracks).
    """
    spec = CITIES[location]
    say(f"{location}: netgenerate --{spec.kind}")
    city = generate_network(spec, cfg, seed, wdir)
    sim_end = (
        cfg.warmup_s
        + max(cfg.min_sim_s, n_scenes * SAMPLES_PER_SCENE * STEP_S / CONCURRENT_SCENES)
        + 30.0
    )
    parking, bays = write_demand(city, cfg, seed, sim_end, wdir / "demand.rou.xml", wdir / "parking.add.xml")
    say(f"{location}: sumo {sim_end:.0f} s")
    t0 = time.perf_counter()
    tracks = run_sumo(city, wdir / "demand.rou.xml", wdir / "parking.add.xml", seed, sim_end, wdir)
    timings[f"sumo:{location}"] = time.perf_counter() - t0
    return city, sim_end, parking, bays, tracks


def _write_map(root: Path, location: str, city: Any, bays: list, tokens: TokenFactory,
               say: Callable[[str], None], timings: dict[str, float]) -> dict[str, Any]:
    """One city's map expansion and semantic prior; returns the geometry summary of ``export_map``."""
    say(f"{location}: map expansion")
    t0 = time.perf_counter()
    map_json, geo = export_map(
        city.net_file,
        location,
        MAP_EXTENTS[location],
        tokens,
        parking_bays=[b.polygon for b in bays],
        vehicle_lengths=longest_vehicles(),
    )
    _write_json(root / "maps" / "expansion" / f"{location}.json", map_json)
    cv2.imwrite(
        str(root / "maps" / f"{MAP_TOKENS[location]}.png"),
        render_prior(geo["drivable"], MAP_EXTENTS[location]),
    )
    timings[f"map:{location}"] = time.perf_counter() - t0
    return geo


def _build_city(root: Path, location: str, mine: list[tuple[str, str]], scene_index: dict[str, int],
                cfg: WorldPreset, seed: int, radius: float, tables: Tables,
                challenge_per_scene: dict[str, int], say: Callable[[str], None],
                timings: dict[str, float]) -> dict[str, Any]:
    """Simulate one city, write its maps and add its scenes ``mine`` [(name, split)] to ``tables``
    (their challenge counts to ``challenge_per_scene``); returns the city's ``world.json`` entry."""
    t_city = time.perf_counter()
    wdir = root / "_sumo" / location
    wdir.mkdir()
    city, sim_end, parking, bays, tracks = _simulate(location, len(mine), cfg, seed, wdir, say, timings)
    geo = _write_map(root, location, city, bays, tables.tokens, say, timings)
    log_token = tables.add_log(location, MAP_TOKENS[location], seed)
    t0 = time.perf_counter()
    rng = random.Random(f"{seed}/{location}/egos")
    egos = select_egos(tracks, location, len(mine), int(cfg.warmup_s / STEP_S), radius, rng)
    parked = parked_rows(tracks, parking, [b.polygon for b in bays])
    for (name, split), (ego, start) in zip(mine, egos, strict=True):
        sc = SceneSpec(name, split, location, ego, start)
        challenge_per_scene[name] = add_scene(tables, sc, tracks, log_token, scene_index[name], radius,
                                              parked)
    timings[f"scenes:{location}"] = time.perf_counter() - t0
    kinds: dict[str, int] = {}
    for t in tracks.agent_types:
        kinds[t] = kinds.get(t, 0) + 1
    spec = CITIES[location]
    entry = {
        "kind": spec.kind,
        "max_lanes": spec.max_lanes,
        "lefthand": spec.lefthand,
        "offset": [round(city.offset[0], 3), round(city.offset[1], 3)],
        "bounds": [round(v, 3) for v in city.bounds],
        "simulated_s": sim_end,
        "sumo_agents": dict(sorted(kinds.items())),
        "scenes": len(mine),
        "map_records": {k: v for k, v in geo["counts"].items() if v},
        "network": city.summary(),
        "repairs": geo["repairs"],
        "challenge_agents": sum(challenge_per_scene[name] for name, _ in mine),
    }
    shutil.copyfile(city.net_file, root / "maps" / f"sumo-{location}.net.xml")
    shutil.rmtree(wdir)
    timings[f"city:{location}"] = time.perf_counter() - t_city
    return entry


def _build_into(
    root: Path,
    cfg: WorldPreset,
    seed: int,
    radius: float,
    say: Callable[[str], None],
    timings: dict[str, float],
) -> dict:
    tables = Tables(TokenFactory(seed))
    (root / "maps" / "expansion").mkdir(parents=True)
    (root / "maps" / "prediction").mkdir(parents=True)
    (root / "_sumo").mkdir()
    allocation = _allocate(cfg.scenes, seed)
    scene_index = {name: i for i, (name, _, _) in enumerate(allocation)}
    challenge_per_scene: dict[str, int] = {}
    cities = {
        location: _build_city(root, location, [(n, s) for n, s, loc in allocation if loc == location],
                              scene_index, cfg, seed, radius, tables, challenge_per_scene, say, timings)
        for location in LOCATIONS
    }
    shutil.rmtree(root / "_sumo")
    # Scenes, samples and their children in scene-name order within a split, like the devkit's tables.
    for name, obj in tables.as_json().items():
        _write_json(root / cfg.version / f"{name}.json", obj)
    ordered = {name: tables.prediction_scenes.get(name, []) for name, _, _ in allocation}
    _write_json(root / "maps" / "prediction" / "prediction_scenes.json", ordered)
    splits: dict[str, dict[str, int]] = {}
    for name, split, _ in allocation:
        entry = splits.setdefault(split, {"scenes": 0, "challenge_agents": 0})
        entry["scenes"] += 1
        entry["challenge_agents"] += challenge_per_scene[name]
    info = {
        "format": WORLD_FORMAT,
        "arguments": {"preset": cfg.name, "seed": seed, "radius": radius},
        "version": cfg.version,
        "sumo_version": sumo_version(),
        "devkit_version": metadata.version("nuscenes-devkit"),
        "step_s": STEP_S,
        "samples_per_scene": SAMPLES_PER_SCENE,
        "splits": splits,
        "counts": {name: len(getattr(tables, name)) for name in Tables.TABLES},
        "cities": cities,
    }
    _write_json(root / "world.json", info)
    return info
