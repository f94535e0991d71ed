"""LayerRasterizer: geometry, composites, and pixel parity with the devkit's own rendering on the mini world.

Parity here runs on 60 samples at the devkit geometry (the slow part is the devkit itself, about 0.2 s a
sample on this machine), 20 at the paper geometry and 15 with agent history; `parallelnet rasterize
--parity 200` measures the full 200.
"""

from __future__ import annotations

import pickle
import pickletools
from pathlib import Path

import cv2
import numpy as np
import pytest

from data.nuscenes_io import DatarootError, open_nuscenes, split_tokens
from data.raster import (
    BASE_LAYERS,
    LANE_HUE_GOAL_DEG,
    PARITY_GOALS,
    LayerRasterizer,
    RasterConfig,
    UnknownTokenError,
    combine,
    parity_report,
    parse_layer_name,
)
from data.raster.windows import LANE_BLOCK, WARP_CALL_PX, block_windows, cheaper_windows

cv2.setNumThreads(1)


def _spread(tokens: list[str], n: int) -> list[str]:
    step = len(tokens) / n
    return [tokens[int(i * step)] for i in range(n)]


@pytest.fixture(scope="module")
def tokens(mini_world: Path) -> list[str]:
    return split_tokens("mini_train", mini_world) + split_tokens("mini_val", mini_world)


@pytest.fixture(scope="module")
def devkit_rasterizer(mini_world: Path, mini_version: str) -> LayerRasterizer:
    return LayerRasterizer(mini_world, mini_version)


def test_parse_layer_name() -> None:
    assert parse_layer_name("drivable") == ("drivable",)
    assert parse_layer_name("drivable+lane") == ("drivable", "lane")
    assert parse_layer_name("ped_crossing+walkway+agents") == ("ped_crossing", "walkway", "agents")
    with pytest.raises(ValueError, match="valid base layers: drivable, lane, ped_crossing, walkway, agents"):
        parse_layer_name("drivable+lanes")
    with pytest.raises(ValueError, match="unknown layer name"):
        parse_layer_name("")


def test_presets_share_the_field_of_view() -> None:
    devkit, paper = RasterConfig.preset("devkit"), RasterConfig.preset("paper")
    assert devkit.image_size == (500, 500) and paper.image_size == (300, 300)
    for c in (devkit, paper):
        assert c.image_size[0] * c.resolution == pytest.approx(50.0)
        assert c.image_size[1] * c.resolution == pytest.approx(50.0)
    assert RasterConfig.from_dict(paper.to_dict()) == paper
    with pytest.raises(ValueError, match="unknown raster preset"):
        RasterConfig.preset("huge")
    with pytest.raises(ValueError, match="resolution"):
        RasterConfig(resolution=0)


def test_combine_is_the_devkit_rule() -> None:
    from nuscenes.prediction.input_representation.combinators import Rasterizer

    rng = np.random.default_rng(0)
    images = []
    for _ in range(3):
        img = rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)
        img[rng.random((40, 50)) < 0.5] = 0
        img[rng.random((40, 50)) < 0.05] = (1, 0, 0)  # grey 0 under BGR2GRAY: the devkit treats it as black
        images.append(img)
    np.testing.assert_array_equal(combine(images), Rasterizer().combine(images))


def test_base_layers_shape_and_content(devkit_rasterizer: LayerRasterizer, tokens: list[str]) -> None:
    inst, samp = tokens[0].split("_")
    layers = devkit_rasterizer.base_layers(inst, samp)
    assert tuple(layers) == BASE_LAYERS
    for img in layers.values():
        assert img.shape == (500, 500, 3) and img.dtype == np.uint8
    # the target agent is drawn red around the devkit's agent pixel (row 400, column 250)
    agents = layers["agents"]
    assert tuple(agents[400, 250]) == (255, 0, 0)
    assert layers["drivable"].any() and layers["lane"].any()
    colours = {tuple(c) for c in np.unique(layers["drivable"].reshape(-1, 3), axis=0).tolist()}
    assert colours == {(0, 0, 0), (255, 255, 255)}
    # the per-part timings (the benchmark's breakdown) cover every layer and do not change the pixels
    timings: dict[str, float] = {}
    timed = devkit_rasterizer.base_layers(inst, samp, timings=timings)
    assert set(timings) == {"lane", "static", "agents"}
    assert all(v >= 0 for v in timings.values()) and sum(timings.values()) > 0
    for name in BASE_LAYERS:
        np.testing.assert_array_equal(timed[name], layers[name])


def test_branch_images_compose_in_order(devkit_rasterizer: LayerRasterizer, tokens: list[str]) -> None:
    inst, samp = tokens[3].split("_")
    names = ["drivable+lane", "lane+agents", "drivable", "agents", "ped_crossing+walkway"]
    imgs = devkit_rasterizer.branch_images(inst, samp, names)
    assert imgs.shape == (5, 3, 500, 500) and imgs.dtype == np.uint8
    base = devkit_rasterizer.base_layers(inst, samp)
    np.testing.assert_array_equal(imgs[2], base["drivable"].transpose(2, 0, 1))
    la = imgs[1].transpose(1, 2, 0)
    agent_px = cv2.cvtColor(base["agents"], cv2.COLOR_BGR2GRAY) > 0  # the devkit's "not black"
    np.testing.assert_array_equal(la[agent_px], base["agents"][agent_px])  # agents drawn over lanes
    lane_only = (cv2.cvtColor(base["lane"], cv2.COLOR_BGR2GRAY) > 0) & ~agent_px
    np.testing.assert_array_equal(la[lane_only], base["lane"][lane_only])
    with pytest.raises(ValueError, match="valid base layers"):
        devkit_rasterizer.branch_images(inst, samp, ["road"])


def _check_goals(report: dict) -> None:
    assert report["samples"] > 0
    for name, goal in PARITY_GOALS.items():
        assert report["layers"][name]["iou"] >= goal, (name, report["layers"][name])
    assert report["layers"]["lane"]["mean_hue_diff_deg"] <= LANE_HUE_GOAL_DEG


def test_parity_with_devkit_default_geometry(
    devkit_rasterizer: LayerRasterizer, mini_world: Path, mini_version: str, tokens: list[str]
) -> None:
    _, helper = open_nuscenes(mini_world, mini_version)
    report = parity_report(devkit_rasterizer, helper, _spread(tokens, 60))
    _check_goals(report)
    assert len(report["devkit_failures"]) <= 3


def test_parity_with_devkit_paper_geometry(mini_world: Path, mini_version: str, tokens: list[str]) -> None:
    _, helper = open_nuscenes(mini_world, mini_version)
    ras = LayerRasterizer(mini_world, mini_version, RasterConfig.preset("paper"))
    report = parity_report(ras, helper, _spread(tokens[7:], 20))
    _check_goals(report)


def test_parity_agents_with_faded_history(mini_world: Path, mini_version: str, tokens: list[str]) -> None:
    _, helper = open_nuscenes(mini_world, mini_version)
    ras = LayerRasterizer(mini_world, mini_version, RasterConfig(seconds_of_history=2.0))
    report = parity_report(ras, helper, _spread(tokens[3:], 15))
    assert report["layers"]["agents"]["iou"] >= PARITY_GOALS["agents"]
    # faded history boxes are darker than the current ones: more than one colour per category
    inst, samp = tokens[40].split("_")
    agents = ras.base_layers(inst, samp)["agents"].reshape(-1, 3)
    assert len(np.unique(agents, axis=0)) > 3


def test_batches_render_the_pixels_of_single_calls(
    devkit_rasterizer: LayerRasterizer, mini_world: Path, mini_version: str, tokens: list[str]
) -> None:
    """``base_layers_batch`` (one pass of array work for samples on several maps) gives exactly the pixels
    of one call per sample, at both geometries and with history fading."""
    t = devkit_rasterizer.annotations
    pairs = [(tok.split("_")[0], tok.split("_")[1]) for tok in _spread(tokens, 24)]
    assert len({t.sample_map[t.sample_id(s)] for _, s in pairs}) > 1
    for cfg in (RasterConfig(), RasterConfig.preset("paper", seconds_of_history=1.0)):
        r = LayerRasterizer(mini_world, mini_version, cfg, annotations=t)
        batch = r.base_layers_batch(pairs)
        assert len(batch) == len(pairs)
        for (inst, samp), got in zip(pairs, batch, strict=True):
            one = r.base_layers(inst, samp)
            for name in BASE_LAYERS:
                np.testing.assert_array_equal(got[name], one[name], err_msg=f"{name} of {inst}_{samp}")
        stacks = r.base_stacks(pairs[:3])
        assert stacks.shape == (3, len(BASE_LAYERS), *cfg.image_size, 3)
        np.testing.assert_array_equal(stacks[1], r.base_stack(*pairs[1]))
    assert devkit_rasterizer.base_layers_batch([]) == []
    with pytest.raises(UnknownTokenError):
        devkit_rasterizer.base_layers_batch([pairs[0], (pairs[0][0], "nosuchsample")])


def test_pickles_without_the_devkit(devkit_rasterizer: LayerRasterizer, tokens: list[str]) -> None:
    inst, samp = tokens[5].split("_")
    before = devkit_rasterizer.base_layers(inst, samp)
    blob = pickle.dumps(devkit_rasterizer)
    globals_used = {
        arg
        for op, arg, _ in pickletools.genops(blob)
        if op.name in ("GLOBAL", "STACK_GLOBAL") and isinstance(arg, str)
    }
    assert not any("NuScenes" in g or "PredictHelper" in g for g in globals_used)
    assert b"nuscenes.nuscenes" not in blob and b"PredictHelper" not in blob
    after = pickle.loads(blob).base_layers(inst, samp)
    for name in BASE_LAYERS:
        np.testing.assert_array_equal(before[name], after[name])


def test_bad_tokens_and_dataroot(
    devkit_rasterizer: LayerRasterizer, tokens: list[str], tmp_path: Path
) -> None:
    inst, samp = tokens[0].split("_")
    with pytest.raises(UnknownTokenError, match="sample token 'nope' is not in this dataset"):
        devkit_rasterizer.base_layers(inst, "nope")
    with pytest.raises(UnknownTokenError, match="instance token"):
        devkit_rasterizer.base_layers("nope", samp)
    with pytest.raises(DatarootError, match="version folder"):
        LayerRasterizer(tmp_path, "v1.0-mini")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    ma, mb = a.any(-1), b.any(-1)
    return float((ma & mb).sum()) / max(1, int((ma | mb).sum()))


def test_canvas_engines_agree_with_direct(mini_world: Path, mini_version: str, tokens: list[str]) -> None:
    """The tile-canvas engines against the per-sample (devkit-exact, tested above) engine, paper geometry."""
    with pytest.raises(ValueError, match="engine must be one of"):
        RasterConfig(engine="gpu")
    direct = LayerRasterizer(mini_world, mini_version, RasterConfig.preset("paper"))
    table = direct.annotations
    hybrid = LayerRasterizer(
        mini_world, mini_version, RasterConfig.preset("paper", engine="canvas"), annotations=table
    )
    full = LayerRasterizer(
        mini_world, mini_version, RasterConfig.preset("paper", engine="canvas_all"), annotations=table
    )
    inter = dict.fromkeys(BASE_LAYERS, 0)
    union = dict.fromkeys(BASE_LAYERS, 0)
    for tok in _spread(tokens[11:], 12):
        inst, samp = tok.split("_")
        ref, hyb, ful = (
            direct.base_layers(inst, samp),
            hybrid.base_layers(inst, samp),
            full.base_layers(inst, samp),
        )
        for name in ("ped_crossing", "walkway", "agents"):  # drawn per sample by the hybrid: identical
            np.testing.assert_array_equal(hyb[name], ref[name])
        np.testing.assert_array_equal(ful["lane"], hyb["lane"])
        for name in BASE_LAYERS:
            assert ful[name].shape == (300, 300, 3) and ful[name].dtype == np.uint8
            ma, mb = ful[name].any(-1), ref[name].any(-1)
            inter[name] += int((ma & mb).sum())
            union[name] += int((ma | mb).sum())
        both = ful["lane"].any(-1) & ref["lane"].any(-1)
        from data.raster.parity import hue_deg

        d = np.abs(hue_deg(ful["lane"][both]) - hue_deg(ref["lane"][both])) % 360
        assert np.minimum(d, 360 - d).mean() <= 5.0
    iou = {n: inter[n] / union[n] for n in BASE_LAYERS}
    assert iou["drivable"] >= 0.97 and iou["lane"] >= 0.88, iou
    assert iou["ped_crossing"] >= 0.92 and iou["walkway"] >= 0.92, iou
    assert hybrid.canvas_bytes > 0 and direct.canvas_bytes == 0


def test_canvas_tiles_capped_and_not_pickled(mini_world: Path, mini_version: str, tokens: list[str]) -> None:
    cfg = RasterConfig.preset("paper", engine="canvas_all")
    roomy = LayerRasterizer(mini_world, mini_version, cfg)
    tight = LayerRasterizer(mini_world, mini_version, cfg, annotations=roomy.annotations, canvas_memory_mb=9)
    tile_bytes = 2 * 2048 * 2048
    for tok in _spread(tokens, 10):
        inst, samp = tok.split("_")
        a, b = roomy.base_layers(inst, samp), tight.base_layers(inst, samp)
        for name in BASE_LAYERS:  # evicted tiles are redrawn identically
            np.testing.assert_array_equal(a[name], b[name])
        assert tight.canvas_bytes <= tile_bytes
    assert roomy.canvas_bytes > tile_bytes  # the samples span several tiles
    blob = pickle.dumps(roomy)
    assert len(blob) < roomy.canvas_bytes / 4  # tiles stay behind; a worker redraws what it needs
    inst, samp = tokens[2].split("_")
    again = pickle.loads(blob)
    assert again.canvas_bytes == 0
    np.testing.assert_array_equal(
        again.base_layers(inst, samp)["lane"], roomy.base_layers(inst, samp)["lane"]
    )


def test_lane_culling_changes_no_output_pixel(
    devkit_rasterizer: LayerRasterizer, mini_world: Path, mini_version: str, tokens: list[str]
) -> None:
    """Segments left out because they cannot reach the crop (found through the map's segment grid, then
    culled exactly) leave every output pixel as drawing every lane of the map does (at both geometries: the
    paper's pixels are larger, its margins in metres smaller)."""
    paper = LayerRasterizer(
        mini_world, mini_version, RasterConfig.preset("paper"), annotations=devkit_rasterizer.annotations
    )
    for r in (devkit_rasterizer, paper):
        t = r.annotations
        thick = r.config.lane_thickness
        skipped = 0
        for tok in _spread(tokens, 12):
            inst, samp = tok.split("_")
            ann, s = t.annotation_id(inst, samp), t.sample_id(samp)
            lanes = r.map_tables(t.sample_map[s]).lanes
            pose = np.array([[*t.xy[ann], t.yaw[ann]]])
            rot = r._rotation(float(t.yaw[ann]))
            every_lane = (lanes.length >= 2)[None]
            full = np.zeros((r._P, r._P, 3), np.uint8)
            culled = np.zeros_like(full)
            r._lane_runs(lanes, every_lane, pose, None).draw(full, 0, thick)
            runs = r._lane_runs(lanes, every_lane, pose, rot[None])
            runs.draw(culled, 0, thick)
            skipped += int((full.any(-1) & ~culled.any(-1)).sum())
            reference = r._warp(full, rot)
            np.testing.assert_array_equal(r._warp(culled, rot), reference)
            # warping only the blocks the drawn segments reach: every drawn pixel is there; values differ
            # only by OpenCV's sub-pixel rounding of a window's coordinates (a few levels, on the fringe)
            windows = block_windows(runs.boxes, r._H, r._W, LANE_BLOCK, which=runs.box_sample, count=1)[0]
            blocks = np.empty((r._H, r._W, 3), np.uint8)
            r._warp_windows(culled, rot, windows, blocks)
            assert _iou(blocks, reference) > 0.998
            assert np.abs(blocks.astype(int) - reference.astype(int)).max() <= 16
        assert skipped > 0  # the culling did leave out canvas pixels outside the crop


def _coverage(windows: list[tuple[int, int, int, int]], H: int, W: int) -> np.ndarray:
    count = np.zeros((H, W), np.int64)
    for r0, r1, c0, c1 in windows:
        assert 0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W
        count[r0:r1, c0:c1] += 1
    return count


@pytest.mark.parametrize("block", [32, (32, 16)])
def test_block_windows_cover_each_touched_block_once(block: int | tuple[int, int]) -> None:
    """Windows of random boxes over several images: every block a box touches is covered exactly once,
    nothing else is; runs of the same columns in consecutive block rows are one window; an image with most
    of its blocks touched is one full warp (None)."""
    rng = np.random.default_rng(7)
    H, W, count = 300, 500, 5
    bh, bw = (block, block) if isinstance(block, int) else block
    n = 60
    centre = rng.uniform(-40, [W + 40, H + 40], (n, 2))
    half = rng.uniform(1, 25, (n, 2))
    boxes = np.concatenate([centre - half, centre + half], 1)  # col0, row0, col1, row1 (inclusive)
    which = np.sort(rng.integers(0, count - 2, n))  # the last image gets no box
    # a vertical bar, alone in its image: the same block columns in every block row
    boxes = np.concatenate([boxes, [[3 * bw + 2, -5, 3 * bw + 5, H + 5]]])
    which = np.concatenate([which, [count - 2]])
    order = np.argsort(which, kind="stable")
    boxes, which = boxes[order], which[order]
    windows = block_windows(boxes, H, W, block, which=which, count=count)
    for k in range(count):
        expect = np.zeros((H, W), np.int64)
        for c0, r0, c1, r1 in boxes[which == k]:
            ys = slice(max(int(np.floor(r0 / bh)), 0) * bh, max(int(np.floor(r1 / bh)) + 1, 0) * bh)
            xs = slice(max(int(np.floor(c0 / bw)), 0) * bw, max(int(np.floor(c1 / bw)) + 1, 0) * bw)
            expect[ys, xs] = 1
        assert windows[k] is not None
        np.testing.assert_array_equal(_coverage(windows[k], H, W), expect)
        tops = {(c0, c1, r0) for r0, _, c0, c1 in windows[k]}
        assert not any((c0, c1, r1) in tops for _, r1, c0, c1 in windows[k])  # merged down the rows
    assert windows[count - 1] == []
    assert windows[count - 2] == [(0, H, 3 * bw, 4 * bw)]
    # nearly everything touched: one full warp
    assert block_windows(np.array([[0.0, 0.0, W - 1.0, H - 1.0]]), H, W, block, which=[0], count=1) == [None]


def test_cheaper_windows_pick_boxes_only_when_cheaper() -> None:
    """Per image, one window per box when that costs less (pixels plus WARP_CALL_PX a window) than its
    block windows; every box stays covered either way."""
    H = W = 256
    small = np.array([[10, 14, 10, 14], [200, 205, 30, 36]])  # r0, r1, c0, c1
    # many boxes of one dense area: one window per box costs more calls than the blocks save
    dense = np.array([[r, r + 6, c, c + 6] for r in range(64, 128, 4) for c in range(64, 128, 4)])
    boxes = np.concatenate([small, dense])
    first = np.array([0, len(small), len(boxes)])
    as_blocks = np.stack([boxes[:, 2], boxes[:, 0], boxes[:, 3] - 1, boxes[:, 1] - 1], -1)
    which = np.repeat([0, 1], np.diff(first))
    blocks = block_windows(as_blocks, H, W, 32, which=which, count=2)
    chosen = cheaper_windows(blocks, boxes, first)
    assert chosen[0] == [tuple(b) for b in small.tolist()]
    assert chosen[1] == blocks[1]
    cost = lambda ws: sum((r1 - r0) * (c1 - c0) + WARP_CALL_PX for r0, r1, c0, c1 in ws)  # noqa: E731
    assert cost(chosen[0]) < cost(blocks[0]) and cost(chosen[1]) <= len(dense) * (36 + WARP_CALL_PX)
    for k, ws in enumerate(chosen):
        cover = _coverage(ws, H, W)
        for r0, r1, c0, c1 in boxes[first[k] : first[k + 1]]:
            assert (cover[r0:r1, c0:c1] > 0).all()


def test_lane_selection_is_the_devkits(devkit_rasterizer: LayerRasterizer, tokens: list[str]) -> None:
    """The lanes drawn for an agent are those the devkit's ``get_records_in_radius`` returns (bounding
    boxes, poses on the polygon, then GEOS), at agent poses and at points off the road."""
    from nuscenes.map_expansion.map_api import NuScenesMap

    r = devkit_rasterizer
    t = r.annotations
    radius = r.config.lane_radius
    rng = np.random.default_rng(3)
    checked = 0
    for tok in _spread(tokens, 8):
        inst, samp = tok.split("_")
        ann, s = t.annotation_id(inst, samp), t.sample_id(samp)
        name = t.sample_map[s]
        lanes = r.map_tables(name).lanes
        nmap = NuScenesMap(dataroot=str(r.dataroot), map_name=name)
        order = [rec["token"] for rec in nmap.lane] + [rec["token"] for rec in nmap.lane_connector]
        for x, y in [t.xy[ann], t.xy[ann] + rng.uniform(-80, 80, 2)]:
            records = nmap.get_records_in_radius(float(x), float(y), radius, ["lane", "lane_connector"])
            want = set(records["lane"]) | set(records["lane_connector"])
            drawn = np.flatnonzero(lanes.length >= 2)
            hit = r._lane_hits(
                lanes, np.array([[x, y, 0.0]]), np.zeros(len(drawn), np.int64), drawn, lanes.start[drawn]
            )
            got = {order[i] for i in drawn[hit]}
            assert got == {tok for tok in want if lanes.length[order.index(tok)] >= 2}
            checked += len(got)
    assert checked > 0


def test_world_tables_concatenate_the_maps(mini_world: Path, mini_version: str, tokens: list[str]) -> None:
    """The batch-wide tables (every prepared map concatenated) find, for a pose on map m, exactly the lane
    segments and static polygons that map's own tables do (indices shifted); they are rebuilt when a batch
    brings a new map and stay out of pickles."""
    from data.raster.map_tables import LaneLayer

    r = LayerRasterizer(mini_world, mini_version)
    t = r.annotations
    by_map: dict[str, list[str]] = {}
    for tok in tokens:
        by_map.setdefault(t.sample_map[t.sample_id(tok.split("_")[1])], []).append(tok)
    names = sorted(by_map)
    assert len(names) >= 2, "the mini world has samples on several maps"
    first = r._world_tables({names[0]})
    assert first.names == (names[0],)
    world = r._world_tables(set(names))
    assert set(world.names) == set(names) and world is r._world_tables({names[1]})  # no rebuild
    offset = 0
    for m, name in enumerate(world.names):
        lanes = r.map_tables(name).lanes
        inst, samp = by_map[name][0].split("_")
        x, y = t.xy[t.annotation_id(inst, samp)]
        box = [np.array([v]) for v in (x - 30.0, y - 30.0, x + 30.0, y + 30.0)]
        seg, _ = lanes.segments_near(*box)
        seg_w, _ = world.lanes.segments_near(*box, maps=np.array([m]))
        assert len(seg) > 0
        np.testing.assert_array_equal(seg_w, seg + offset)
        np.testing.assert_array_equal(world.lanes.poses[seg_w], lanes.poses[seg])
        offset += len(lanes.poses)
        mine = world.static_map == m
        np.testing.assert_array_equal(world.static.bbox[mine], r.map_tables(name).static.bbox)
    alone = LaneLayer.concat([r.map_tables(names[0]).lanes])
    np.testing.assert_array_equal(alone._cell_key, r.map_tables(names[0]).lanes._cell_key)
    assert pickle.loads(pickle.dumps(r))._world is None
