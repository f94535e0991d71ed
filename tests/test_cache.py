"""The raster cache as a user meets it: `rasterize --config` at the config's geometry, training from the cache
(the same images and losses as rasterizing on the fly), caches from another dataroot refused, `--verify`."""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from data.cache import CacheError, open_cache
from launch.cli import main as cli_main
from launch.config import RunConfig, load_config
from tests.settings import CACHE_SPLIT, TINY_PRESET, TINY_RUN_STEPS, TINY_TRAINING, tiny_run_args

SPLIT = CACHE_SPLIT
TINY = [*TINY_TRAINING, "train.epochs=1"]


def _cfg(world: Path, *extra: str) -> RunConfig:
    return load_config(
        TINY_PRESET, [f"data.dataroot={json.dumps(str(world))}", "data.version=v1.0-mini", *TINY, *extra]
    )


def _rasterize(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, list[str]]:
    """``parallelnet rasterize ...``: its exit code and the lines it wrote to stderr."""
    capsys.readouterr()
    rc = cli_main(["rasterize", *argv, "--quiet"])
    return rc, capsys.readouterr().err.strip().splitlines()


@pytest.mark.timeout(240)
def test_rasterize_config_writes_the_config_geometry_and_the_dataroot_identity(
    quick_cache: Path, mini_world: Path
) -> None:
    from data.nuscenes_io import dataroot_identity

    manifest = json.loads((quick_cache / SPLIT / "manifest.json").read_text())
    assert manifest["image_size"] == [64, 64]
    assert manifest["config"] == load_config("quick").raster.to_raster_config().to_dict()
    assert manifest["dataroot_sha256"] == dataroot_identity(mini_world, "v1.0-mini")
    assert manifest["split"] == SPLIT and manifest["counts"]["samples"] == len(manifest["tokens"]) > 0
    # --image-size alone gives the same geometry as the quick config
    assert (
        cli_main(
            [
                "rasterize",
                "--dataroot",
                str(mini_world),
                "--split",
                SPLIT,
                "--image-size",
                "64",
                "--out",
                str(quick_cache / SPLIT),
                "--quiet",
            ]
        )
        == 0
    ), "the same geometry and data: the finished cache is reused, not refused"


@pytest.mark.timeout(300)
def test_training_from_the_cache_sees_the_on_the_fly_images_and_losses(
    quick_cache: Path, mini_world: Path, tiny_run: Path, tmp_path: Path
) -> None:
    from data.atomic import read_jsonl
    from launch.training.build import build_dataset
    from parallel_backbones.checkpoint import read_checkpoint

    cached = build_dataset(_cfg(mini_world, f"data.cache={json.dumps(str(quick_cache))}"), SPLIT)
    live = build_dataset(_cfg(mini_world), SPLIT)
    assert cached.cache is not None and live.rasterizer is not None
    rows = list(range(0, len(live), 7))
    for a, b in zip(cached.__getitems__(rows), live.__getitems__(rows), strict=True):
        assert a["images"].shape == (4, 3, 64, 64)
        torch.testing.assert_close(a["images"], b["images"], rtol=0, atol=0)
        assert a["sample_token"] == b["sample_token"]
        torch.testing.assert_close(a["target"], b["target"], rtol=0, atol=0)

    # `parallelnet train --set data.cache=ROOT` (the session's tiny run) trains what rasterizing on the fly
    # trains: the same command without the cache
    live = tmp_path / "live"
    argv = tiny_run_args(mini_world, quick_cache, live)
    at = next(i for i, a in enumerate(argv) if a.startswith("data.cache="))
    del argv[at - 1 : at + 1]  # its --set
    assert cli_main(["train", *argv]) == 0
    logs = {k: read_jsonl(run / "metrics.jsonl") for k, run in (("cached", tiny_run), ("live", live))}
    losses = {k: [r.get("loss", r.get("val_loss")) for r in v] for k, v in logs.items()}
    assert [r["kind"] for r in logs["cached"]] == [r["kind"] for r in logs["live"]]
    assert sum(r["kind"] == "train" for r in logs["cached"]) == TINY_RUN_STEPS
    assert losses["cached"] == losses["live"]
    a, b = (read_checkpoint(run / "last.pt")["model"] for run in (tiny_run, live))
    for name in b:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)
    assert not load_config(str(live / "config.toml")).data.cache  # it really rasterized on the fly


@pytest.mark.timeout(240)
def test_missing_cache_names_the_command_that_builds_it(mini_world: Path, tmp_path: Path) -> None:
    """The trainer's error is one line, and its command rasterizes exactly what the trainer asks for."""
    from launch.commands import rasterize
    from launch.training.build import build_dataset

    cfg = _cfg(mini_world, f"data.cache={json.dumps(str(tmp_path / 'none'))}")
    with pytest.raises(CacheError, match="no raster cache") as info:
        build_dataset(cfg, SPLIT)
    msg = str(info.value)
    assert "\n" not in msg
    cmd = shlex.split(msg.split("`")[1])
    assert cmd[:2] == ["parallelnet", "rasterize"]
    parser = __import__("argparse").ArgumentParser()
    rasterize.add_arguments(parser)
    args = parser.parse_args(cmd[2:])
    job = rasterize.resolve_job(args)
    assert job.config == cfg.raster.to_raster_config()
    assert Path(job.dataroot).resolve() == mini_world.resolve()
    assert (job.version, job.splits, args.out) == ("v1.0-mini", [SPLIT], tmp_path / "none" / SPLIT)


@pytest.mark.timeout(240)
def test_cache_from_another_dataroot_is_refused(
    quick_cache: Path, mini_world: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Same version and split, other data: refused in one line naming the fix; a copy of the same dataroot
    elsewhere is the same data and is accepted."""
    from launch.training.build import build_dataset

    copy = tmp_path / "copy"
    shutil.copytree(mini_world, copy)
    folder = quick_cache / SPLIT
    open_cache(folder, dataroot=copy, version="v1.0-mini", split=SPLIT, verify="none")  # same data
    table = copy / "v1.0-mini" / "sample_annotation.json"
    anns = json.loads(table.read_text())
    anns[0]["translation"][0] += 1.0  # another world: one box a metre to the side
    table.write_text(json.dumps(anns))
    with pytest.raises(CacheError, match="made from other data") as info:
        build_dataset(_cfg(copy, f"data.cache={json.dumps(str(quick_cache))}"), SPLIT)
    assert "\n" not in str(info.value) and "--force" in str(info.value)
    assert str(copy) in str(info.value)
    rc, lines = _rasterize(
        capsys, "--verify", "--out", str(folder), "--dataroot", str(copy), "--split", SPLIT
    )
    assert rc == 1
    assert len(lines) == 1 and "made from other data" in lines[0] and "parallelnet rasterize" in lines[0]


@pytest.mark.timeout(240)
def test_verify_finds_flipped_bytes_that_a_size_check_passes(
    quick_cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "cache"
    shutil.copytree(quick_cache / SPLIT, folder)
    rc, lines = _rasterize(capsys, "--verify", "--out", str(folder))
    assert rc == 0 and "sha256 verified" in lines[-1]
    shard = folder / "shards" / "shard_00001.npy"
    data = bytearray(shard.read_bytes())
    for k in (200, len(data) // 2, len(data) - 3):  # past the header: pixels, not shape
        data[k] ^= 0x5A
    shard.write_bytes(bytes(data))
    open_cache(folder, verify="size")  # a size check cannot see it
    with pytest.raises(CacheError, match="checksum mismatch"):
        open_cache(folder, verify="full")
    rc, lines = _rasterize(capsys, "--verify", "--out", str(folder))
    assert rc == 1 and len(lines) == 1, lines
    assert "shard_00001.npy: checksum mismatch" in lines[0] and "parallelnet rasterize" in lines[0]
    # the named fix re-renders the damaged shard only, and the cache verifies again
    fix = shlex.split(lines[0].split("`")[1])
    rc, lines = _rasterize(capsys, *fix[2:])
    assert rc == 0 and "1 rendered" in lines[-1], lines
    assert _rasterize(capsys, "--verify", "--out", str(folder))[0] == 0
    np.testing.assert_array_equal(np.load(shard), np.load(quick_cache / SPLIT / "shards" / "shard_00001.npy"))


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("argv", "expect"),
    [
        (["--out", "A", "--cache", "B"], "not both"),
        (["--set", "raster.image_size=64", "--out", "A"], "give --config too"),
        (["--config", "quick", "--preset", "paper", "--out", "A"], "drop --preset"),
        (["--dataroot", "W", "--image-size", "0", "--out", "A"], "positive number of pixels"),
        (["--dataroot", "W", "--image-size", "11", "--out", "A"], "divides"),
        (["--dataroot", "W", "--split", "mini_train", "--split", "mini_val", "--out", "A"], "one split"),
        (["--dataroot", "W"], "--out CACHE"),
        (["--config", "quick", "--set", "raster.image_size=-1", "--cache", "A"], "image_size"),
    ],
)
def test_bad_rasterize_flags_are_one_line_exit_2(
    argv: list[str],
    expect: str,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    rc, lines = _rasterize(capsys, *argv)
    assert rc == 2 and len(lines) == 1 and expect in lines[0], lines
    assert not any(tmp_path.iterdir()), "nothing is written on bad flags"
