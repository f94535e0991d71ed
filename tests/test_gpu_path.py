"""The GPU path's launch-level claims, checked through the command line on the CPU: bf16 autocast reaches
the branch-parallel ranks (``--nproc 2`` trains what one bf16 process trains, not fp32), the same command
run twice writes the same losses step for step (``gpu.channels_last=auto`` is a rule, not a timing), a
setting pair that cannot run is refused at load, and one branch executor that fails costs a benchmark only
its own row."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from launch.cli import main
from tests.settings import TINY_PRESET, TINY_TRAINING

PG_TIMEOUT_S = 30


def _train(mini_world: Path, cache: Path, out: Path, nproc: int, *sets: str) -> list[float]:
    """Train the tiny preset into ``out`` (4 steps) and return its per-step losses."""
    argv = ["train", "--config", TINY_PRESET, "--dataroot", str(mini_world), "--version", "v1.0-mini",
            "--out", str(out), "--nproc", str(nproc), "--max-steps", "4"]
    for kv in [*TINY_TRAINING, f"data.cache={json.dumps(str(cache))}", f"dist.timeout_s={PG_TIMEOUT_S}",
               "gpu.channels_last=auto", *sets]:
        argv += ["--set", kv]
    assert main(argv) == 0
    lines = (out / "metrics.jsonl").read_text().splitlines()
    return [r["loss"] for r in map(json.loads, lines) if r["kind"] == "train"]


@pytest.mark.timeout(300)
def test_bf16_reaches_the_ranks_and_the_same_command_trains_the_same_numbers(
    mini_world: Path, quick_cache: Path, tmp_path: Path
) -> None:
    one = _train(mini_world, quick_cache, tmp_path / "bf16-1", 1, "gpu.autocast=bf16")
    two = _train(mini_world, quick_cache, tmp_path / "bf16-2", 2, "gpu.autocast=bf16")
    again = _train(mini_world, quick_cache, tmp_path / "bf16-2-again", 2, "gpu.autocast=bf16")
    fp32 = _train(mini_world, quick_cache, tmp_path / "fp32-2", 2)
    fp32_again = _train(mini_world, quick_cache, tmp_path / "fp32-2-again", 2)
    assert len(one) == len(two) == 4
    # within bf16 rounding of one process under the same autocast (the ranks' wire is float32) ...
    assert two == pytest.approx(one, rel=5e-3)
    # ... and not what float32 trains: the ranks did run in bf16
    assert max(abs(a - b) for a, b in zip(two, fp32, strict=True)) > 1e-5
    # the same command twice: the same losses, step for step (memory format by rule, not by a timing)
    assert again == two and fp32_again == fp32
    saved = (tmp_path / "bf16-2" / "config.toml").read_text()
    assert 'channels_last = "on"' in saved  # what auto was resolved to, recorded in the run folder


def test_batched_under_bf16_is_refused_at_load(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    argv = ["train", "--config", TINY_PRESET, "--out", str(tmp_path / "run"), "--set",
            "gpu.branch_executor=batched", "--set", "gpu.autocast=bf16"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pytorch#192617" in err and "sequential" in err
    assert not (tmp_path / "run").exists()


def test_an_executor_that_fails_costs_the_comparison_only_its_row() -> None:
    from launch.benchmarks.executors import executor_comparison
    from launch.benchmarks.harness import make_config

    cfg = make_config(TINY_PRESET, ["gpu.autocast=bf16"], True, "cpu")
    comp = executor_comparison(cfg, batch=4, warmup=1, steps=1, repeats=1, train=True)
    rows = {r["executor"]: r for r in comp["rows"]}
    assert "pytorch#192617" in rows["batched"]["error"]  # vmap would leave it in float32: not run
    assert rows["sequential"]["samples_per_s"] > 0 and rows["streams"]["samples_per_s"] > 0
    assert comp["fastest"] in ("sequential", "streams")
