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
from tests.settings import TINY_PRESET, TINY_RUN_STEPS, tiny_run_args


def _losses(run: Path) -> list[float]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r["loss"] for r in map(json.loads, lines) if r["kind"] == "train"]


def _train(mini_world: Path, cache: Path, out: Path, nproc: int, *sets: str) -> list[float]:
    """The session's tiny run (``tests.settings.tiny_run_args``: 4 steps, ``gpu.channels_last=auto``) with
    ``sets`` into ``out``; its per-step losses."""
    assert main(["train", *tiny_run_args(mini_world, cache, out, *sets), "--nproc", str(nproc)]) == 0
    return _losses(out)


@pytest.mark.timeout(300)
def test_bf16_reaches_the_ranks_and_the_same_command_trains_the_same_numbers(
    mini_world: Path, quick_cache: Path, tmp_path: Path
) -> None:
    """The ranks' wire is float32, so their fusion's elementwise ops see widened bf16 values where one bf16
    process keeps bf16: the first step (the same weights and batch) is within 1e-4 of one bf16 process and
    more than 5e-4 (relative) from float32; the later steps drift by a few bf16 roundings (2^-8 = 3.9e-3
    relative; up to 1.8e-2 measured over seeds 0-2 at step 4), so they are bounded by 3e-2. float32 trains
    the same in one process and on two ranks (tests/test_layouts.py), so one float32 process is what the
    ranks would train without autocast. The best-mode fallback is ``closest`` here: a random pick (the
    session run's) would turn bf16 rounding into other draws."""
    sets = ("loss.fallback=closest",)
    one = _train(mini_world, quick_cache, tmp_path / "bf16-1", 1, *sets, "gpu.autocast=bf16")
    again = _train(mini_world, quick_cache, tmp_path / "bf16-1-again", 1, *sets, "gpu.autocast=bf16")
    two = _train(mini_world, quick_cache, tmp_path / "bf16-2", 2, *sets, "gpu.autocast=bf16")
    fp32 = _train(mini_world, quick_cache, tmp_path / "fp32-1", 1, *sets)
    assert len(one) == len(two) == len(fp32) == TINY_RUN_STEPS
    # the first step: one bf16 process's loss, not float32's (the ranks did run in bf16) ...
    assert two[0] == pytest.approx(one[0], rel=1e-4) and abs(two[0] - fp32[0]) > 5e-4 * abs(fp32[0])
    # ... and every later step within a few bf16 roundings of it
    assert two == pytest.approx(one, rel=3e-2)
    # the same command twice: the same losses, step for step (memory format by rule, not by a timing)
    assert again == one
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
