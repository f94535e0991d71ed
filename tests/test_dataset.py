"""Sample index, raster cache and PredictionDataset on the mini world (real devkit, files and workers)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader, DistributedSampler

from data.cache import CacheError, build_cache, open_cache
from data.dataset import PredictionDataset
from data.index import SampleIndex, build_index
from data.nuscenes_io import open_nuscenes
from data.raster import BASE_LAYERS, LayerRasterizer, RasterConfig

PAPER_BRANCHES = ["drivable+lane", "lane+agents", "drivable", "agents"]
SMALL = RasterConfig(resolution=0.5)  # 100 x 100 px over the devkit's field of view: small, fast caches


@pytest.fixture(scope="module")
def index(mini_world: Path, mini_version: str) -> SampleIndex:
    return build_index(mini_world, mini_version, "mini_val")


@pytest.fixture(scope="module")
def small_rasterizer(mini_world: Path, mini_version: str) -> LayerRasterizer:
    return LayerRasterizer(mini_world, mini_version, SMALL)


def test_index_matches_the_devkit(
    index: SampleIndex, mini_world: Path, mini_version: str, tmp_path: Path
) -> None:
    _, helper = open_nuscenes(mini_world, mini_version)
    assert len(index) > 0 and index.meta["split"] == "mini_val"
    for i in np.linspace(0, len(index) - 1, 25).astype(int):
        inst, samp = index.instance_tokens[i], index.sample_tokens[i]
        fut = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=True)
        np.testing.assert_array_equal(index.future[i], fut)
        ann = helper.get_sample_annotation(inst, samp)
        np.testing.assert_array_equal(index.translation[i], ann["translation"][:2])
        np.testing.assert_array_equal(index.rotation[i], ann["rotation"])
        raw = np.array(
            [
                helper.get_velocity_for_agent(inst, samp),
                helper.get_acceleration_for_agent(inst, samp),
                helper.get_heading_change_rate_for_agent(inst, samp),
            ]
        )
        np.testing.assert_array_equal(index.state_valid[i], np.isfinite(raw))
        np.testing.assert_allclose(index.state[i], np.nan_to_num(raw, nan=0.0), rtol=1e-6, atol=1e-6)
        assert index.map_names[i] == helper.get_map_name_from_sample_token(samp)
    assert np.isfinite(index.state).all()
    path = index.save(tmp_path / "idx" / "mini_val.npz")
    again = SampleIndex.load(path)
    for name in SampleIndex._ARRAYS:
        np.testing.assert_array_equal(getattr(again, name), getattr(index, name))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable sample index"):
        SampleIndex.load(path)


def test_index_bad_split(mini_world: Path, mini_version: str, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown split 'mini_test'"):
        build_index(mini_world, mini_version, "mini_test")
    # the same world with an empty challenge split file
    root = tmp_path / "empty"
    (root / "maps" / "prediction").mkdir(parents=True)
    (root / mini_version).symlink_to(mini_world / mini_version)
    (root / "maps" / "expansion").symlink_to(mini_world / "maps" / "expansion")
    for png in (mini_world / "maps").glob("*.png"):
        (root / "maps" / png.name).symlink_to(png)
    (root / "maps" / "prediction" / "prediction_scenes.json").write_text("{}")
    with pytest.raises(ValueError, match="no challenge agents"):
        build_index(root, mini_version, "mini_val")


def test_dataset_items_and_loader(index: SampleIndex, small_rasterizer: LayerRasterizer) -> None:
    sub = index.subset(np.arange(12))
    ds = PredictionDataset(sub, PAPER_BRANCHES, rasterizer=small_rasterizer)
    item = ds[0]
    assert item["images"].shape == (4, 3, 100, 100) and item["images"].dtype == torch.uint8
    assert item["state"].dtype == torch.float32 and item["state"].shape == (3,)
    assert item["state_valid"].dtype == torch.bool
    assert item["target"].dtype == torch.float32 and item["target"].shape == (12, 2)
    assert item["translation"].dtype == torch.float64 and item["rotation"].shape == (4,)
    assert item["instance_token"] == sub.instance_tokens[0]
    expected = small_rasterizer.branch_images(sub.instance_tokens[0], sub.sample_tokens[0], PAPER_BRANCHES)
    np.testing.assert_array_equal(item["images"].numpy(), expected)
    # the loader's batched fetch renders a batch at once: the same items as one at a time
    batch = ds.__getitems__([5, 0, -1])
    for got, i in zip(batch, [5, 0, len(ds) - 1], strict=True):
        one = ds[i]
        assert got["sample_token"] == one["sample_token"]
        torch.testing.assert_close(got["images"], one["images"], rtol=0, atol=0)
        torch.testing.assert_close(got["target"], one["target"])
    with pytest.raises(IndexError, match="out of range"):
        ds.__getitems__([0, len(ds)])
    serial = list(DataLoader(ds, batch_size=4, num_workers=0))
    parallel = list(DataLoader(ds, batch_size=4, num_workers=2, multiprocessing_context="spawn"))
    assert len(serial) == len(parallel) == 3
    for a, b in zip(serial, parallel, strict=True):
        assert a["images"].shape == (4, 4, 3, 100, 100)
        torch.testing.assert_close(a["images"], b["images"], rtol=0, atol=0)
        torch.testing.assert_close(a["target"], b["target"])
        assert a["sample_token"] == b["sample_token"]
    seen = []
    for rank in range(2):
        sampler = DistributedSampler(ds, num_replicas=2, rank=rank, shuffle=True, seed=3)
        seen += [t for batch in DataLoader(ds, batch_size=3, sampler=sampler) for t in batch["sample_token"]]
    assert sorted(seen) == sorted(sub.sample_tokens.tolist())
    with pytest.raises(ValueError, match="valid base layers"):
        PredictionDataset(sub, ["drivable+roads"], rasterizer=small_rasterizer)
    with pytest.raises(ValueError, match="exactly one image source"):
        PredictionDataset(sub, PAPER_BRANCHES)


@pytest.mark.timeout(240)
def test_cache_build_resume_and_damage(
    mini_world: Path, mini_version: str, index: SampleIndex, small_rasterizer: LayerRasterizer, tmp_path: Path
) -> None:
    out = tmp_path / "cache"
    summary = build_cache(
        out, mini_world, mini_version, "mini_val", SMALL, workers=2, shard_size=64, progress=False
    )
    assert summary["complete"] and summary["num_samples"] == len(index)
    assert summary["rendered"] == summary["num_shards"] == (len(index) + 63) // 64
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["version"] == mini_version and manifest["split"] == "mini_val"
    assert manifest["config"] == SMALL.to_dict() and manifest["counts"]["samples"] == len(index)
    assert all(len(s["sha256"]) == 64 for s in manifest["shards"])

    cache = open_cache(out, config=SMALL, dataroot=mini_world, version=mini_version, split="mini_val")
    from_cache = PredictionDataset(index, PAPER_BRANCHES, cache=out)
    live = PredictionDataset(index, PAPER_BRANCHES, rasterizer=small_rasterizer)
    for i in (0, 70, len(index) - 1):
        torch.testing.assert_close(from_cache[i]["images"], live[i]["images"], rtol=0, atol=0)
    row = cache.rows_for([index.tokens[5]])[0]
    stack = cache.base_stack(row)
    assert stack.shape == (len(BASE_LAYERS), 100, 100, 3)
    batch = next(iter(DataLoader(from_cache, batch_size=8, num_workers=2, multiprocessing_context="spawn")))
    assert batch["images"].shape == (8, 4, 3, 100, 100)

    # resume: only the missing shard is rendered again, the result is identical
    shard = out / "shards" / "shard_00002.npy"
    before = shard.read_bytes()
    shard.unlink()
    (out / "manifest.json").unlink()
    with pytest.raises(CacheError, match="incomplete"):
        open_cache(out)
    again = build_cache(
        out, mini_world, mini_version, "mini_val", SMALL, workers=1, shard_size=64, progress=False
    )
    assert again["complete"] and again["rendered"] == 1 and again["reused"] == summary["num_shards"] - 1
    assert shard.read_bytes() == before

    # a flipped byte and a truncated shard are detected, never used
    data = bytearray(before)
    data[-1000] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(CacheError, match="checksum mismatch"):
        open_cache(out)
    shard.write_bytes(before[:-4096])
    with pytest.raises(CacheError, match="truncated"):
        open_cache(out, verify="size")
    shard.write_bytes(before)
    open_cache(out)

    # another config: refused with the fix, both when reading and when building into the same folder
    with pytest.raises(CacheError, match="--force"):
        open_cache(out, config=RasterConfig.preset("paper"))
    with pytest.raises(CacheError, match="--force"):
        build_cache(out, mini_world, mini_version, "mini_val", RasterConfig(resolution=0.25), progress=False)
    with pytest.raises(CacheError, match="not in the cache"):
        PredictionDataset(build_index(mini_world, mini_version, "mini_train"), PAPER_BRANCHES, cache=cache)
    # another map-layer engine is another config; a manifest from before RasterConfig.engine means "direct"
    with pytest.raises(CacheError, match="engine"):
        open_cache(out, config=RasterConfig.from_dict({**SMALL.to_dict(), "engine": "canvas"}))
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    del manifest["config"]["engine"]
    manifest_path.write_text(json.dumps(manifest))
    assert len(open_cache(out, config=SMALL, verify="size")) == len(cache)


@pytest.mark.timeout(240)
def test_cache_split_across_ranks(mini_world: Path, mini_version: str, tmp_path: Path) -> None:
    out = tmp_path / "ranked"
    first = build_cache(
        out, mini_world, mini_version, "mini_val", SMALL, shard_size=128, rank=1, world_size=2, progress=False
    )
    assert not first["complete"] and not (out / "manifest.json").exists()
    with pytest.raises(CacheError, match="incomplete"):
        open_cache(out)
    second = build_cache(
        out, mini_world, mini_version, "mini_val", SMALL, shard_size=128, rank=0, world_size=2, progress=False
    )
    assert second["complete"] and first["rendered"] + second["rendered"] == second["num_shards"]
    assert len(open_cache(out)) == second["num_samples"]


def test_rasterize_command(mini_world: Path, mini_version: str, tmp_path: Path) -> None:
    from launch.cli import main

    report = tmp_path / "parity.json"
    rc = main(
        [
            "rasterize",
            "--dataroot",
            str(mini_world),
            "--version",
            mini_version,
            "--split",
            "mini_val",
            "--parity",
            "8",
            "--parity-json",
            str(report),
            "--quiet",
        ]
    )
    assert rc == 0
    assert json.loads(report.read_text())["samples"] == 8
    rc = main(
        [
            "rasterize",
            "--dataroot",
            str(mini_world),
            "--version",
            mini_version,
            "--split",
            "mini_test",
            "--out",
            str(tmp_path / "c"),
            "--quiet",
        ]
    )
    assert rc != 0
