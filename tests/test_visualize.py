"""Pictures: the raster geometry they draw with, and each PNG command on the mini world."""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
import torch
from nuscenes.prediction.helper import convert_global_coords_to_local

from launch.evaluation import evaluate, pictures, plot_curves, plots

VERSION = "v1.0-mini"
SPLIT = "mini_val"

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def helper(mini_world):
    from data.nuscenes_io import open_nuscenes

    return open_nuscenes(mini_world, VERSION)[1]


@pytest.fixture(scope="module")
def cv_run(mini_world, tmp_path_factory):
    root = tmp_path_factory.mktemp("vis") / "constant_velocity"
    evaluate.evaluate_baseline("constant_velocity", mini_world, VERSION, SPLIT, out_dir=root / "eval" / SPLIT)
    return root


def _png(path) -> np.ndarray:
    assert path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    assert img[..., :3].std() > 0.05  # not a blank canvas
    return img


def test_geometry_matches_the_rasterizer():
    from data.raster import RasterConfig

    for cfg in (RasterConfig(), RasterConfig(resolution=50 / 112),
                RasterConfig(meters_ahead=30, meters_behind=20, meters_left=10, meters_right=40)):
        g = plots.geometry_of(cfg)
        assert g.shape == cfg.image_size
        # the agent sits at the centre of the devkit's square canvas, minus the crop offsets
        rows, cols = cfg.crop
        assert g.agent_row == pytest.approx(cfg.side_pixels / 2 - rows.start)
        assert g.agent_col == pytest.approx(cfg.side_pixels / 2 - cols.start)
        ahead = g.to_pixels(np.array([0.0, 10.0]))
        right = g.to_pixels(np.array([5.0, 0.0]))
        assert ahead[0] == pytest.approx(g.agent_col)
        assert ahead[1] == pytest.approx(g.agent_row - 10 / cfg.resolution)
        assert right[0] == pytest.approx(g.agent_col + 5 / cfg.resolution)


def test_drawn_ground_truth_lies_on_the_drawn_road(mini_world, helper):
    """Orientation check: the ground-truth futures, mapped to pixels the way the pictures map them, land
    on the drivable-area raster (a mirrored or rotated mapping would put them off the road), and the
    target agent's red box is where the geometry puts the agent."""
    from data.nuscenes_io import split_tokens
    from data.raster import RasterConfig

    rasterizer = plots.make_rasterizer(mini_world, VERSION)
    assert isinstance(rasterizer.config, RasterConfig)
    g = plots.geometry_of(rasterizer.config)
    on_road, total, agent_hits = 0, 0, 0
    toks = split_tokens(SPLIT, mini_world)
    for token in toks[:: max(1, len(toks) // 15)]:
        inst, samp = token.split("_")
        layers = rasterizer.base_layers(inst, samp)
        ann = helper.get_sample_annotation(inst, samp)
        gt = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
        px = g.to_pixels(convert_global_coords_to_local(gt, ann["translation"], ann["rotation"]))
        h, w = g.shape
        for c, r in px.astype(int):
            if 0 <= r < h and 0 <= c < w:
                total += 1
                on_road += bool(layers["drivable"][r, c].any())
        ar, ac = int(g.agent_row), int(g.agent_col)
        agent_hits += bool(layers["agents"][ar, ac, 0] > 200)
    assert total > 50
    assert on_road / total > 0.9
    assert agent_hits >= 0.9 * len(toks[:: max(1, len(toks) // 15)])


def test_prediction_grid_png(cv_run, helper, tmp_path):
    from launch.cli import main

    out = tmp_path / "pred.png"
    assert main(["visualize", "predictions", "--run", str(cv_run), "--split", SPLIT, "--n", "4",
                 "--cols", "2", "--select", "turning", "--out", str(out)]) == 0
    _png(out)
    sub = json.loads((cv_run / "eval" / SPLIT / "submission.json").read_text())
    idx = plots.select_samples(sub, helper, 6, "turning")
    assert len(set(idx)) == 6
    # the first half: the sharpest left turn, the sharpest right turn of another scene, then the next
    # left turn of a third scene (distinct situations, not one intersection three times)
    angles, scenes = [], []
    for p in sub:
        ann = helper.get_sample_annotation(p["instance"], p["sample"])
        gt = helper.get_future_for_agent(p["instance"], p["sample"], 6, in_agent_frame=False)
        end = convert_global_coords_to_local(gt, ann["translation"], ann["rotation"])[-1]
        angles.append(np.arctan2(end[0], max(end[1], 1e-3)))  # + to the right
        scenes.append(helper.data.get("sample", p["sample"])["scene_token"])
    assert angles[idx[0]] == pytest.approx(min(angles)) and angles[idx[0]] < 0
    assert angles[idx[1]] > 0
    assert len({scenes[i] for i in idx[:3]}) == min(3, len(set(scenes)))
    if scenes[int(np.argmax(angles))] != scenes[idx[0]]:
        assert angles[idx[1]] == pytest.approx(max(angles))


def test_missing_evaluation_is_a_clear_error(tmp_path, capsys):
    from launch.cli import main

    assert main(["visualize", "predictions", "--run", str(tmp_path), "--out", str(tmp_path / "x.png")]) == 2
    assert "parallelnet evaluate --run" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_layer_panel_png(mini_world, tmp_path):
    out = pictures.draw_layers(mini_world, VERSION, tmp_path / "layers.png", SPLIT, 0)
    _png(out)


def test_curves_png(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": s, "loss": 5.0 / (1 + s), "samples_per_s": 40.0 + s % 3} for s in range(1, 60)]
    rows += [{"step": 30, "epoch": 0, "val_loss": 1.2, "val_minADE_5": 2.0, "val_minADE_10": 1.5,
              "val_minFDE_1": 6.0, "val_MissRate_5": 0.6},
             {"step": 59, "epoch": 1, "val_loss": 1.0, "val_minADE_5": 1.6, "val_minADE_10": 1.2,
              "val_minFDE_1": 5.0, "val_MissRate_5": 0.5}]
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n{\"step\": 6")  # live tail
    assert len(plot_curves.read_metrics_jsonl(run / "metrics.jsonl")) == len(rows)
    fig = plot_curves.plot_training_curves({"run": run})
    val_ax = fig.axes[1]
    assert any(len(line.get_xdata()) == 2 for line in val_ax.get_lines())  # two validation points drawn
    assert any(list(line.get_ydata()) == [0.6, 0.5] for line in fig.axes[2].get_lines())
    _png(plots.save_figure(fig, tmp_path / "curves.png"))
    with pytest.raises(plots.VisualizeError, match="metrics.jsonl"):
        plot_curves.plot_training_curves({"none": tmp_path / "none"})


def test_world_map_png(mini_world, tmp_path):
    _png(pictures.draw_map(mini_world, VERSION, tmp_path / "map.png", SPLIT))


def test_fusion_png_draws_every_branch_beside_the_fused_modes(tiny_run, tmp_path, monkeypatch):
    from launch.cli import main

    run = tiny_run  # the session's tiny run: 4 branches; visualize writes only --out
    grids = []

    def keep(*args, **kwargs):  # the real figure, kept to read its panels
        grids.append(plots.plot_fusion_grid(*args, **kwargs))
        return grids[-1]

    monkeypatch.setattr(pictures, "plot_fusion_grid", keep)
    out = tmp_path / "fusion.png"
    assert main(["visualize", "fusion", "--run", str(run), "--split", SPLIT, "--n", "3", "--top-k", "2",
                 "--out", str(out)]) == 0
    _png(out)
    titles = [ax.get_title() for ax in grids[0].axes]
    assert len(titles) == 3 * 5  # 3 agents x (fused + 4 branches)
    assert titles[0].startswith("fused") and titles[1].startswith("branch 1: drivable+lane")
    assert all("minADE2" in t for t in titles)
    legend = [t.get_text() for t in grids[0].legends[0].get_texts()]
    assert any("ground truth" in t for t in legend) and any("opacity by probability" in t for t in legend)


def test_fan_in_picture_is_the_runners_placement(tmp_path, capsys):
    """The README's picture is drawn from the runner's own placement: one column a rank, the fusion on
    the rank of branch row 0 of each dp column; a layout the runner refuses is refused here too."""
    from launch.cli import main
    from launch.evaluation.plot_fanin import plot_fan_in

    fig = plot_fan_in(list(plots.PAPER_BRANCHES), 8)
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert sum(t.startswith("rank ") for t in texts) == 8
    assert sum("Set Transformer fusion" in t for t in texts) == 2  # dp = 2: one fusion per column
    assert "fusion on ranks 0, 1" in fig.axes[0].get_title()
    out = tmp_path / "fan.png"
    assert main(["visualize", "fan-in", "--world-size", "4", "--out", str(out)]) == 0
    _png(out)
    assert main(["visualize", "fan-in", "--world-size", "6", "--out", str(tmp_path / "six.png")]) == 2
    assert "cannot place 4 branches on 6 ranks" in capsys.readouterr().err
    assert not (tmp_path / "six.png").exists()
