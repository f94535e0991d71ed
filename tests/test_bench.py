"""`bench --quick` runs every benchmark for a step or two so they never rot (no timing is asserted)."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from launch.cli import main as cli_main
from parallel_backbones.distributed import available_cores

ROOT = Path(__file__).resolve().parent.parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _finite_positive(x: float) -> bool:
    return math.isfinite(x) and x > 0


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


@pytest.mark.timeout(600)
def test_infer_benchmark_quick_via_the_script(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "launch" / "bench.py"), "infer", "--quick", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=220,
    )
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
    for name in ("train", "infer", "raster", "loss", "all"):
        assert name in err


@pytest.mark.timeout(240)
def test_loss_benchmark_dispatch(tmp_path: Path) -> None:
    if importlib.util.find_spec("launch.benchmarks.loss") is None:
        pytest.skip("launch.benchmarks.loss is not in the tree yet")
    assert cli_main(["bench", "loss", "--quick", "--out", str(tmp_path)]) == 0


@pytest.mark.timeout(300)
def test_raster_benchmark_dispatch(tmp_path: Path, mini_world: Path) -> None:
    if importlib.util.find_spec("launch.benchmarks.raster") is None:
        pytest.skip("launch.benchmarks.raster is not in the tree yet")
    assert (
        cli_main(["bench", "raster", "--quick", "--out", str(tmp_path), "--dataroot", str(mini_world)]) == 0
    )
    result = json.loads((tmp_path / "raster.json").read_text())
    for geometry in ("devkit", "paper"):
        m = result["single_process"][geometry]
        assert 1 <= m["devkit_samples_timed"] == m["devkit_samples"] - len(m["devkit_failures"])
        assert _finite_positive(m["devkit_samples_per_cpu_s"]) and _finite_positive(m["speedup_cpu"])
    assert all(_finite_positive(r["steady_samples_per_s"]) for r in result["loader"])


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
