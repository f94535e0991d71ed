"""The world map of one location with its agents' tracks (``parallelnet visualize map``; matplotlib, Agg
backend): drivable area, ped crossings, walkways, lane outlines, vehicle and pedestrian tracks."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from launch.evaluation.plots import AGENT_COLOR, VisualizeError  # noqa: E402

MAP_STYLES = (("drivable_area", "#d4d4d4", 1.0), ("ped_crossing", "#f4c542", 0.8),
              ("walkway", "#b7dfb3", 0.8))
PEDESTRIAN_COLOR = "#111111"  # black: no vehicle colour is near it
VEHICLE_COLORS = tuple(plt.get_cmap("tab10")(i) for i in (0, 1, 3, 4, 5, 9))  # no greens, greys or pinks


def plot_world_map(
    nusc: Any,
    dataroot: str | Path,
    map_name: str | None = None,
    scene_names: set[str] | None = None,
    max_tracks: int = 400,
) -> plt.Figure:
    """One map location: drivable area, lanes, ped crossings, walkways, and the annotated tracks of
    vehicles (a colour each, ``VEHICLE_COLORS``) and pedestrians (black) of its scenes (optionally only
    ``scene_names``).

    :raises VisualizeError: no scenes, or ``map_name`` has none."""
    from data.nuscenes_io import open_map

    scenes_by_map: dict[str, list[dict]] = defaultdict(list)
    for scene in nusc.scene:
        if scene_names is not None and scene["name"] not in scene_names:
            continue
        scenes_by_map[nusc.get("log", scene["log_token"])["location"]].append(scene)
    if not scenes_by_map:
        raise VisualizeError("no scenes to draw (is the split empty for this dataroot?)")
    if map_name is None:
        map_name = max(scenes_by_map, key=lambda k: len(scenes_by_map[k]))
    if map_name not in scenes_by_map:
        raise VisualizeError(
            f"map {map_name!r} has no scenes here; maps with scenes: {sorted(scenes_by_map)}"
        )
    nmap = open_map(dataroot, map_name)
    fig, ax = plt.subplots(figsize=(10, 10))
    _draw_map(ax, nmap)
    scenes = scenes_by_map[map_name]
    tracks, categories = _tracks(nusc, scenes)
    shown, n_veh, n_ped = _draw_tracks(ax, tracks, categories, max_tracks)
    ego = np.array([_ego_start(nusc, s) for s in scenes])
    ax.plot(ego[:, 0], ego[:, 1], "*", color=AGENT_COLOR, ms=8, label="scene start (ego)")
    ax.plot([], [], "-", color=VEHICLE_COLORS[0],
            label=f"vehicle tracks ({n_veh}, one colour each, arrow at end)")
    ax.plot([], [], "-", color=PEDESTRIAN_COLOR, label=f"pedestrian tracks ({n_ped})")
    ax.autoscale_view()
    ax.set_aspect("equal")
    ax.set(
        xlabel="x (m, global)",
        ylabel="y (m, global)",
        title=f"{map_name} (1 of the {len(scenes_by_map)} cities with scenes here): {len(scenes)} scenes, "
        f"{len(tracks)} tracked agents ({shown} tracks drawn)",
    )
    for layer, color, alpha in MAP_STYLES:
        ax.fill([], [], fc=color, alpha=alpha, label=layer.replace("_", " "))
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


def _draw_map(ax: Any, nmap: Any) -> None:
    """The map's polygon layers (``MAP_STYLES``, holes in white) and its lanes' outlines."""
    from matplotlib.patches import Polygon as MplPolygon

    for layer, color, alpha in MAP_STYLES:
        for rec in getattr(nmap, layer):
            tokens = rec.get("polygon_tokens") or ([rec["polygon_token"]] if "polygon_token" in rec else [])
            for tok in tokens:
                poly = nmap.extract_polygon(tok)
                if poly.is_empty:
                    continue
                ax.add_patch(MplPolygon(np.asarray(poly.exterior.coords)[:, :2], closed=True, fc=color,
                                        ec="none", alpha=alpha))
                for hole in poly.interiors:
                    ax.add_patch(MplPolygon(np.asarray(hole.coords)[:, :2], closed=True, fc="white",
                                            ec="none"))
    for rec in nmap.lane + nmap.lane_connector:  # lane outlines only: the road stays readable
        poly = nmap.extract_polygon(rec["polygon_token"])
        if not poly.is_empty:
            ax.add_patch(MplPolygon(np.asarray(poly.exterior.coords)[:, :2], closed=True, fc="none",
                                    ec="#8c9fc4", lw=0.4, alpha=0.8))


Tracks = dict[str, list[tuple[float, float, int]]]  # instance token -> (x, y, timestamp) points


def _tracks(nusc: Any, scenes: list[dict]) -> tuple[Tracks, dict[str, str]]:
    """Every annotated instance's (x, y, timestamp) points over ``scenes``, and its category."""
    tracks: Tracks = defaultdict(list)
    categories: dict[str, str] = {}
    for scene in scenes:
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                tracks[ann["instance_token"]].append(
                    (ann["translation"][0], ann["translation"][1], sample["timestamp"])
                )
                categories[ann["instance_token"]] = ann["category_name"]
            token = sample["next"]
    return tracks, categories


def _draw_tracks(
    ax: Any, tracks: Tracks, categories: dict[str, str], max_tracks: int
) -> tuple[int, int, int]:
    """At most ``max_tracks`` tracks (a seeded choice), vehicles with an arrow at the end; -> (tracks
    drawn, vehicles, pedestrians)."""
    rng = np.random.default_rng(0)
    keys = sorted(tracks)
    if len(keys) > max_tracks:
        keys = sorted(rng.choice(keys, max_tracks, replace=False).tolist())
    n_veh = n_ped = 0
    for k in keys:
        pts = np.array(sorted(tracks[k], key=lambda t: t[2]))[:, :2]
        is_ped = categories[k].startswith("human")
        n_ped += is_ped
        n_veh += not is_ped
        color = PEDESTRIAN_COLOR if is_ped else VEHICLE_COLORS[n_veh % len(VEHICLE_COLORS)]
        ax.plot(pts[:, 0], pts[:, 1], "-", lw=1.0 if is_ped else 1.3, alpha=0.8, color=color)
        if len(pts) >= 2 and not is_ped:  # direction of travel at the track's end
            ax.annotate(
                "", xy=pts[-1], xytext=pts[-2], arrowprops={"arrowstyle": "->", "color": color, "lw": 1.0}
            )
    return len(keys), n_veh, n_ped


def _ego_start(nusc: Any, scene: dict) -> list[float]:
    """The ego vehicle's (x, y) at the scene's first sample."""
    sample = nusc.get("sample", scene["first_sample_token"])
    lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
    return nusc.get("ego_pose", lidar["ego_pose_token"])["translation"][:2]
