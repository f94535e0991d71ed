"""The embedded world: built with the real SUMO, loaded and checked with the real nuscenes-devkit."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from nuscenes.eval.prediction.splits import get_prediction_challenge_split
from nuscenes.map_expansion import arcline_path_utils
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.utils.splits import create_splits_scenes

from data.nuscenes_io import MAP_EXTENTS, DatarootError, default_splits, open_nuscenes, split_tokens
from data.world import presets
from data.world.build import WorldExistsError, build_world
from data.world.check import check_world
from data.world.network import SumoError
from tests.conftest import needs_sumo

VERSION = "v1.0-mini"


def _json_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.json"))}


def test_devkit_loads_mini_world(mini_world: Path) -> None:
    nusc, helper = open_nuscenes(mini_world, VERSION)
    assert len(nusc.scene) == 10
    scenes = create_splits_scenes()
    names = {s["name"] for s in nusc.scene}
    assert names == set(scenes["mini_train"]) | set(scenes["mini_val"])
    train = get_prediction_challenge_split("mini_train", dataroot=str(mini_world))
    val = get_prediction_challenge_split("mini_val", dataroot=str(mini_world))
    assert len(train) + len(val) >= 100 and len(val) > 0
    for tok in train[:: max(1, len(train) // 50)] + val[:: max(1, len(val) // 20)]:
        inst, samp = tok.split("_")
        assert helper.get_future_for_agent(inst, samp, 6, in_agent_frame=True).shape == (12, 2)
        assert helper.get_past_for_agent(inst, samp, 2, in_agent_frame=True).shape == (4, 2)
    for location in MAP_EXTENTS:
        m = NuScenesMap(str(mini_world), map_name=location)
        assert m.lane and m.lane_connector and m.drivable_area and m.walkway and m.ped_crossing
        # get_closest_lane works (it crashes on lanes without arclines) and finds the lane under its centre
        lane = m.lane[len(m.lane) // 2]
        pts = arcline_path_utils.discretize_lane(m.arcline_path_3[lane["token"]], 1.0)
        x, y = pts[len(pts) // 2][:2]
        assert m.get_closest_lane(x, y, radius=3.0) == lane["token"]
        assert m.layers_on_point(x, y)["drivable_area"] != ""


def test_check_passes_with_baselines(mini_world: Path) -> None:
    report = check_world(mini_world)
    assert report.ok, report.failures
    assert report.embedded_world and report.eval_split == "mini_val"
    gt = report.baselines["ground_truth"]
    assert gt["MinADEK_1"] == 0.0 and gt["OffRoadRate"] <= 0.01
    cv, oracle = report.baselines["ConstantVelocityHeading"], report.baselines["PhysicsOracle"]
    assert oracle["MinADEK_1"] <= cv["MinADEK_1"] + 1e-9  # the oracle picks the best physics model per agent
    assert oracle["MissRateTopK_2_1"] >= 0.5
    for split in ("mini_train", "mini_val"):
        st = report.splits[split]
        assert st["challenge_agents"] > 0 and 0.0 <= st["turning_fraction"] <= 1.0


def test_lane_arclines_reproduce_sumo_lane_shapes(mini_world: Path) -> None:
    sumolib = pytest.importorskip("sumolib", reason="reads the SUMO networks with sumolib")
    from shapely.geometry import LineString, Point

    from data.world.presets import LOCATIONS
    from data.world.tokens import TokenFactory

    tokens = TokenFactory(0)
    for location in LOCATIONS:
        net = sumolib.net.readNet(str(mini_world / "maps" / f"sumo-{location}.net.xml"), withInternal=True)
        m = NuScenesMap(str(mini_world), map_name=location)
        checked = 0
        for edge in net.getEdges(withInternal=True)[::7]:
            for lane in edge.getLanes():
                tok = tokens.token("lane", location, lane.getID())
                if tok not in m.arcline_path_3:
                    continue
                shape = LineString(lane.getShape())
                pts = arcline_path_utils.discretize_lane(m.arcline_path_3[tok], 0.5)
                err = max(shape.distance(Point(p[0], p[1])) for p in pts)
                assert err < 0.01, (location, lane.getID(), err)
                # the discretised path covers the whole lane
                assert (
                    abs(math.dist(pts[0][:2], shape.coords[0]) + math.dist(pts[-1][:2], shape.coords[-1]))
                    < 0.02
                )
                checked += 1
        assert checked > 5


def test_boxes_face_their_motion_and_futures_point_ahead(mini_world: Path) -> None:
    nusc, helper = open_nuscenes(mini_world, VERSION)
    diffs, ahead = [], []
    for inst in nusc.instance[::3]:
        if "vehicle.car" not in nusc.get("category", inst["category_token"])["name"]:
            continue
        a = nusc.get("sample_annotation", inst["first_annotation_token"])
        while a["next"]:
            b = nusc.get("sample_annotation", a["next"])
            dx, dy = b["translation"][0] - a["translation"][0], b["translation"][1] - a["translation"][1]
            if math.hypot(dx, dy) > 2.5:  # > 5 m/s: heading is well defined
                w, z = a["rotation"][0], a["rotation"][3]
                yaw = 2 * math.atan2(z, w)
                diffs.append(abs((math.atan2(dy, dx) - yaw + math.pi) % (2 * math.pi) - math.pi))
            a = b
    assert len(diffs) > 100
    assert np.median(diffs) < math.radians(3)  # yaw = radians(90 - SUMO angle), box centre on the path
    for tok in split_tokens("mini_train", mini_world)[::10]:
        inst, samp = tok.split("_")
        if helper.get_velocity_for_agent(inst, samp) > 3.0:
            ahead.append(helper.get_future_for_agent(inst, samp, 6, in_agent_frame=True)[-1, 1])
    assert len(ahead) > 5 and np.median(ahead) > 10.0  # agent frame: heading is +y


@needs_sumo
def test_same_seed_gives_identical_json(mini_world: Path, tmp_path: Path) -> None:
    # Built again by the CLI in another process with another hash seed: nothing may depend on either.
    again = tmp_path / "again"
    repo = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "launch.cli", "world", "--out", str(again), "--preset", "mini", "--no-check"]
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    proc = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "mini_train" in proc.stdout  # the rich summary
    a, b = _json_files(mini_world), _json_files(again)
    assert a.keys() == b.keys() and len(a) == 13 + 4 + 2  # tables, map expansion, prediction, world.json
    different = [k for k in a if a[k] != b[k]]
    assert not different
    tokens = json.loads(a["v1.0-mini/sample_annotation.json"])
    assert all(len(r["token"]) == 32 and "_" not in r["token"] for r in tokens)


def test_check_detects_broken_invariants(mini_world: Path, tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(mini_world, broken)
    tables = broken / VERSION
    scene = json.loads((tables / "scene.json").read_text())
    scene[0]["nbr_samples"] = 39
    (tables / "scene.json").write_text(json.dumps(scene))
    anns = json.loads((tables / "sample_annotation.json").read_text())
    anns[5]["translation"][0] = -3.0
    (tables / "sample_annotation.json").write_text(json.dumps(anns))
    inst = json.loads((tables / "instance.json").read_text())
    inst[3]["nbr_annotations"] += 1
    (tables / "instance.json").write_text(json.dumps(inst))
    pred = json.loads((broken / "maps/prediction/prediction_scenes.json").read_text())
    name = next(n for n, v in pred.items() if v)
    last_ann = next(a for a in anns if a["next"] == "" and a["prev"] != "")
    pred[name].append(f"{last_ann['instance_token']}_{last_ann['sample_token']}")  # its last annotation
    pred[name].append(f"{'0' * 32}_{last_ann['sample_token']}")  # an instance that does not exist
    (broken / "maps/prediction/prediction_scenes.json").write_text(json.dumps(pred))
    report = check_world(broken, max_agents=20)
    assert not report.ok
    failed = " | ".join(report.failures)
    assert "scenes: sample chains" in failed
    assert "annotations: inside the map extent" in failed
    assert "instances: annotation chains" in failed
    assert "12 future annotations" in failed
    assert "annotated at their samples" in failed


def test_refuses_non_empty_out_and_unknown_preset(tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(WorldExistsError, match="--force"):
        build_world(out, preset="mini")
    assert (out / "keep.txt").read_text() == "mine"
    with pytest.raises(ValueError, match="mini, small, full"):
        build_world(tmp_path / "x", preset="huge")
    from launch.cli import main

    assert main(["world", "--out", str(out), "--preset", "mini"]) == 2
    assert main(["world", "--out", str(tmp_path / "y"), "--preset", "huge"]) == 2
    assert not (tmp_path / "y").exists()


def test_missing_sumo_binary_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    sumo = pytest.importorskip("sumo", reason="hides the eclipse-sumo package's binaries")

    monkeypatch.setenv("PATH", str(tmp_path))  # nothing on PATH ...
    monkeypatch.setattr(sumo, "SUMO_HOME", str(tmp_path / "no-sumo"))  # ... nor in the package
    with pytest.raises(SumoError, match="netgenerate.*pip install eclipse-sumo"):
        build_world(tmp_path / "w", preset="mini")
    assert not (tmp_path / "w").exists()


@needs_sumo
def test_failure_part_way_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A real failure after SUMO ran: traffic too sparse to find an ego car for every scene.
    tiny = presets.WorldPreset(
        "tiny",
        "v1.0-mini",
        {"mini_train": 8, "mini_val": 2},
        city_size=520.0,
        warmup_s=5.0,
        min_sim_s=10.0,
        vehicles_per_s_per_lane_km=0.0002,
    )
    monkeypatch.setitem(presets.PRESETS, "tiny", tiny)
    out = tmp_path / "w"
    with pytest.raises(RuntimeError, match="ego windows"):
        build_world(out, preset="tiny")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left behind either


def test_nuscenes_io_errors(mini_world: Path, tmp_path: Path) -> None:
    assert default_splits("v1.0-mini") == ("mini_train", "mini_val")
    assert default_splits("v1.0-trainval") == ("train", "val")
    with pytest.raises(DatarootError, match="v1.0-trainval"):
        open_nuscenes(mini_world, "v1.0-trainval")
    with pytest.raises(DatarootError, match="parallelnet world"):
        open_nuscenes(tmp_path / "nothing", VERSION)
    a = open_nuscenes(mini_world, VERSION)
    assert open_nuscenes(str(mini_world), VERSION) is a  # cached per process
    with pytest.raises(ValueError, match="unknown split"):
        split_tokens("test", mini_world)
    empty = tmp_path / "empty"
    (empty / "maps" / "prediction").mkdir(parents=True)
    (empty / "maps" / "prediction" / "prediction_scenes.json").write_text("{}")
    with pytest.raises(ValueError, match="no challenge agents"):
        split_tokens("val", empty)
    assert len(split_tokens("mini_val", mini_world)) > 0


@needs_sumo
def test_terminated_build_leaves_nothing(tmp_path: Path) -> None:
    out = tmp_path / "w"
    repo = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "launch.cli", "world", "--out", str(out), "--preset", "mini", "--no-check"]
    proc = subprocess.Popen(cmd, cwd=repo, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".w.building-*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the build ended before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=120) != 0
    assert list(tmp_path.iterdir()) == []  # neither --out nor the temporary folder
