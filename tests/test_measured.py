"""The benchmarks and the parity check: every figure they report is measured, finite and positive and in
their JSON, or the command fails saying why (exit code 1, nothing written).

``bench ... --quick`` runs each benchmark for a step or two (no speed is asserted: the machine's speed is
not the code's), so that none of them rots; ``python launch/bench.py`` is the same entry.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import pytest

from data.raster import BASE_LAYERS, LayerRasterizer, RasterConfig, parity_report
from launch.cli import main as cli_main
from parallel_backbones.distributed import available_cores
from tests.settings import ROOT, run_command

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _finite_positive(x: float) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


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
def test_loss_benchmark_measures_both_losses_and_fails_when_they_differ(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A regression of our loss must not be reported as a speed-up (the fault is injected on purpose)."""
    import fusion.losses

    real = fusion.losses.mtp_loss
    assert cli_main(["bench", "loss", "--quick", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "loss.json").read_text())
    assert result["same_value"] and abs(result["ours_value"] - result["devkit_value"]) < 1e-5
    for key in ("ours_ms", "devkit_ms", "speedup"):
        assert _finite_positive(result[key]), key
    assert result["ours_ms_min"] <= result["ours_ms"] <= result["ours_ms_max"]
    assert result["devkit_ms_min"] <= result["devkit_ms"] <= result["devkit_ms_max"]
    assert result["speedup"] == pytest.approx(result["devkit_ms"] / result["ours_ms"])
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


# ------------------------------------------------------------------------------ bench ... --quick
@pytest.mark.timeout(600)
def test_train_benchmark_quick(tmp_path: Path) -> None:
    assert cli_main(["bench", "train", "--quick", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "train.json").read_text())
    layouts = {r["layout"] for r in result["rows"]}
    assert "single" in layouts
    if available_cores() >= 2:
        assert {"ddp", "branch"} <= layouts
        assert {r["micro_batches"] for r in result["rows"] if r["layout"] == "branch"} == {1, 2}
    for r in result["rows"]:
        assert _finite_positive(r["samples_per_s"]) and r["min"] <= r["samples_per_s"] <= r["max"]
        if r["layout"] == "branch":
            assert r["bound"] >= 1.0
    assert _finite_positive(result["stages"]["T_b"]) and _finite_positive(result["stages"]["T_f"])
    assert result["machine"]["cores"] == available_cores()
    assert (tmp_path / "train.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.timeout(300)
def test_infer_benchmark_quick_via_the_script(tmp_path: Path) -> None:
    proc = run_command([sys.executable, str(ROOT / "launch" / "bench.py"), "infer", "--quick", "--out",
                        str(tmp_path)], 240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "infer.json").read_text())
    models = {r["model"] for r in result["rows"]}
    assert models == {"ParallelNet", "devkit MTP"}
    assert {r["layout"] for r in result["rows"] if r["model"] == "ParallelNet"} >= {"single"}
    assert all(_finite_positive(r["ms_per_scene"]) for r in result["rows"])
    assert (tmp_path / "infer.png").read_bytes()[:8] == PNG_MAGIC
    assert "inference latency" in proc.stdout
    ex = result["executors"]  # the branch-executor comparison on this device (docs/gpu.md)
    assert [r["executor"] for r in ex["rows"]] == ["sequential", "streams", "batched"]
    assert all(_finite_positive(r["ms_per_scene"]) for r in ex["rows"])
    assert ex["auto"] in {r["runs_as"] for r in ex["rows"]} and "branch executors" in proc.stdout


def test_bench_without_a_benchmark_lists_them(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["bench"]) == 2
    err = capsys.readouterr().err
    for name in ("train", "infer", "raster", "loss", "memory-format", "all"):
        assert name in err


def _numbers(x: object) -> list[float]:
    """Every number in ``x`` (a number, or lists and dicts of them, nested)."""
    if isinstance(x, bool):
        return []
    if isinstance(x, int | float):
        return [x]
    if isinstance(x, dict):
        return [v for item in x.values() for v in _numbers(item)]
    if isinstance(x, list):
        return [v for item in x for v in _numbers(item)]
    return []


# the raster fields that may be zero: a direct engine has no canvas; a loader without workers has none
MAY_BE_ZERO = {"canvas_mb", "workers", "worker_peak_rss_mb", "worker_private_mb"}


def _assert_every_figure_measured(fields: dict, label: str) -> None:
    """Every number of ``fields`` finite and positive (those of ``MAY_BE_ZERO`` finite and >= 0)."""
    for key, value in fields.items():
        for x in _numbers(value):
            ok = math.isfinite(x) and (x >= 0 if key in MAY_BE_ZERO else x > 0)
            assert ok, f"{label}: {key} = {value}"


@pytest.mark.timeout(300)
def test_raster_benchmark_quick(tmp_path: Path, mini_world: Path) -> None:
    """Every figure of ``raster.json`` (each geometry and engine, each loader row) is measured, finite and
    positive, and the derived ones agree with what they derive from."""
    argv = ["bench", "raster", "--quick", "--out", str(tmp_path), "--dataroot", str(mini_world)]
    assert cli_main(argv) == 0
    result = json.loads((tmp_path / "raster.json").read_text())
    assert set(result["single_process"]) == {"devkit", "devkit/canvas", "paper", "paper/canvas"}
    for geometry, m in result["single_process"].items():
        assert 1 <= m["devkit_samples_timed"] == m["devkit_samples"] - len(m["devkit_failures"])
        _assert_every_figure_measured(m, geometry)
        assert m["engine"] == ("canvas" if geometry.endswith("/canvas") else "direct")
        assert (m["canvas_mb"] > 0) == (m["engine"] == "canvas")
        assert m["speedup"] == pytest.approx(m["ours_samples_per_s"] / m["devkit_samples_per_s"], rel=1e-6)
        assert m["speedup_cpu"] == pytest.approx(m["ours_samples_per_cpu_s"] / m["devkit_samples_per_cpu_s"],
                                                 rel=1e-6)
        assert m["ours_ms_per_sample"] == pytest.approx(1000 / m["ours_samples_per_s"], rel=1e-6)
        assert m["devkit_ms_per_sample"] == pytest.approx(1000 / m["devkit_samples_per_s"], rel=1e-6)
        assert len(m["devkit_cpu_s_per_repeat"]) == m["repeats"]
        assert {k: len(v) for k, v in m["ours_cpu_s_per_repeat"].items()} == dict.fromkeys(
            ("one", "new", "reuse"), m["repeats"])
        assert m["ms_per_part"] and m["image_size"][0] == m["image_size"][1]
    assert result["loader"]
    for r in result["loader"]:
        _assert_every_figure_measured(r, f"loader, {r['workers']} workers")
        assert r["samples"] > 0 and r["steady_samples_per_s"] > 0
        assert len(r["worker_peak_rss_mb"]) == len(r["worker_private_mb"]) == r["workers"]


@pytest.mark.timeout(240)
def test_memory_format_benchmark_measures_every_size(tmp_path: Path) -> None:
    assert cli_main(["bench", "memory-format", "--quick", "--sizes", "64,96", "--batch", "2",
                     "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "memory_format.json").read_text())
    assert [r["image_size"] for r in result["rows"]] == [64, 96]
    for r in result["rows"]:
        assert _finite_positive(r["speedup"])
        assert r["auto"] == ("on" if r["speedup"] >= result["min_speedup"] else "off")
    assert cli_main(["bench", "memory-format", "--quick", "--sizes", "8", "--out", str(tmp_path / "x")]) == 1
    assert not (tmp_path / "x" / "memory_format.json").exists()
