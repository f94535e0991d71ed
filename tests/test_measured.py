"""Figures that cannot be reported without being measured: parity, the raster and loss benchmarks, bench all.

Each reported figure comes from at least one real measurement, or the command fails saying why.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from data.raster import BASE_LAYERS, LayerRasterizer, RasterConfig, parity_report
from launch.cli import main as cli_main

# a 4 m x 4 m view: most agents have no pedestrian crossing within 2 m
TINY_VIEW = RasterConfig(resolution=0.1, meters_ahead=2, meters_behind=2, meters_left=2, meters_right=2)


def test_parity_of_no_sample_measures_nothing(mini_world: Path, mini_version: str) -> None:
    """Nothing compared (as when the devkit fails on every sample): no IoU, not a perfect one."""
    from data.nuscenes_io import open_nuscenes
    from data.raster import parity_problems

    _, helper = open_nuscenes(mini_world, mini_version)
    report = parity_report(LayerRasterizer(mini_world, mini_version), helper, [])
    assert report["samples"] == 0
    for name in BASE_LAYERS:
        m = report["layers"][name]
        assert m["iou"] is None and m["worst_sample_iou"] is None and m["identical_pixels"] is None, name
    assert report["layers"]["lane"]["mean_hue_diff_deg"] is None
    assert parity_problems(report) == ["no sample was compared (no samples given): nothing was measured"]
    failed = {**report, "devkit_failures": ["i_s: AttributeError: ..."]}
    assert "the devkit failed on all 1" in parity_problems(failed)[0]


@pytest.mark.timeout(240)
def test_parity_command_fails_on_a_layer_nothing_drew(
    mini_world: Path, mini_version: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from data.nuscenes_io import open_nuscenes, split_tokens

    tokens = split_tokens("mini_val", mini_world)
    ras = LayerRasterizer(mini_world, mini_version, TINY_VIEW)
    token = next(t for t in tokens if not ras.base_layers(*t.split("_"))["ped_crossing"].any())
    _, helper = open_nuscenes(mini_world, mini_version)
    report = parity_report(ras, helper, [token])
    assert report["samples"] == 1
    crossing = report["layers"]["ped_crossing"]
    assert crossing["drawn_pixels"] == 0, "precondition: the devkit draws no crossing either"
    assert crossing["iou"] is None and crossing["measured_samples"] == 0
    assert report["layers"]["agents"]["iou"] is not None  # the target is always drawn

    config = tmp_path / "tiny.toml"
    config.write_text(
        "[raster]\nimage_size = 40\nmeters_ahead = 2.0\nmeters_behind = 2.0\nmeters_left = 2.0\n"
        "meters_right = 2.0\n"
    )
    out = tmp_path / "parity.json"
    argv = ["rasterize", "--config", str(config), "--dataroot", str(mini_world), "--version", mini_version]
    capsys.readouterr()
    rc = cli_main([*argv, "--split", "mini_val", "--parity", "--tokens", token, "--parity-json", str(out)])
    captured = capsys.readouterr()
    assert rc == 1
    assert "ped_crossing: not measured" in captured.err and "goals met" not in captured.out
    saved = json.loads(out.read_text())
    assert saved["goals_met"] is False and saved["layers"]["ped_crossing"]["iou"] is None


def test_raster_benchmark_times_only_the_devkit_calls_that_rendered() -> None:
    from launch.benchmarks.raster_timing import time_calls

    def render(instance: str, sample: str) -> None:
        if instance == "bad":  # burns CPU, then fails like the devkit's get_map_mask crash
            t0 = time.process_time()
            while time.process_time() - t0 < 0.3:
                pass
            raise AttributeError("'MultiPolygon' object has no attribute 'exterior'")

    failures: list[str] = []
    wall, cpu, done = time_calls(render, ["a_1", "bad_2", "c_3"], failures)
    assert done == 2 and len(failures) == 1 and failures[0].startswith("bad_2")
    assert cpu < 0.3, "the failed call's time was counted"
    failures.clear()
    assert time_calls(render, ["bad_1"], failures)[2] == 0


def test_raster_benchmark_refuses_an_unmeasurable_loader_rate(
    mini_world: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["bench", "raster", "--dataroot", str(mini_world), "--out", str(tmp_path)]
    assert cli_main([*argv, "--samples", "16", "--batch-size", "16"]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "fewer than two batches" in lines[0]
    assert not any(tmp_path.iterdir())


@pytest.mark.timeout(240)
def test_loss_benchmark_fails_when_the_two_losses_differ(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A regression of our loss must not be reported as a speed-up (the fault is injected on purpose)."""
    import fusion.losses

    real = fusion.losses.mtp_loss
    assert cli_main(["bench", "loss", "--quick", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "loss.json").read_text())
    assert result["same_value"] and abs(result["ours_value"] - result["devkit_value"]) < 1e-5
    (tmp_path / "loss.json").unlink()

    def off_by_a_bit(*args: object, **kwargs: object):  # type: ignore[no-untyped-def]
        loss, best = real(*args, **kwargs)
        return loss * 1.01, best

    monkeypatch.setattr(fusion.losses, "mtp_loss", off_by_a_bit)
    capsys.readouterr()
    assert cli_main(["bench", "loss", "--quick", "--out", str(tmp_path)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert "the losses differ" in lines[-1] and lines[-1].startswith("error:")
    assert not (tmp_path / "loss.json").exists()


def test_bench_all_without_a_dataroot_runs_nothing_and_says_why(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["bench", "all", "--quick", "--out", str(tmp_path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--dataroot" in lines[0] and "nothing was run" in lines[0]
    assert not any(tmp_path.iterdir())
