"""``launch/gpu_check.sh`` without a GPU: its dry run lists every step within 7 minutes, without CUDA it
says so in one line and exits 2, and its summary reads the steps' records against the goals."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

from launch.benchmarks.gpu_summary import main as summary_main

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "launch" / "gpu_check.sh"


def _run(*args: str, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=60,
                          env={**os.environ, **env})


def test_dry_run_lists_every_step_within_seven_minutes() -> None:
    res = _run("--dry-run")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    steps = {line.split()[0]: int(line.split()[1].rstrip("s")) for line in lines[1:-1]}
    assert list(steps) == ["env", "tests", "infer", "train", "summary"]
    assert sum(steps.values()) <= 420 and f"{sum(steps.values())}s" in lines[-1]
    assert "2 and 4 ranks sharing it" in res.stdout and "1-rank NCCL step" in res.stdout


def test_without_a_gpu_it_says_so_in_one_line_and_exits_2(tmp_path: Path) -> None:
    res = _run(OUT=str(tmp_path / "out"), CUDA_VISIBLE_DEVICES="")
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "no CUDA device" in res.stderr
    assert not (tmp_path / "out").exists()  # nothing written
    assert _run("--bogus").returncode == 2


def _write(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def test_summary_reads_steps_tests_and_benchmarks_against_the_goals(tmp_path: Path) -> None:
    steps = [{"step": "env", "rc": 0, "seconds": 3, "limit": 15},
             {"step": "train", "rc": 124, "seconds": 150, "limit": 150}]
    (tmp_path / "steps.jsonl").write_text("".join(json.dumps(s) + "\n" for s in steps))
    (tmp_path / "tests.xml").write_text('<testsuites><testsuite tests="9" failures="1" errors="0" '
                                        'skipped="2"></testsuite></testsuites>')
    row = {"model": "ParallelNet", "layout": "single", "label": "ParallelNet, 1 process", "ms_per_scene": 0.8,
           "ms_min": 0.7, "ms_max": 0.9}
    _write(tmp_path / "infer_bf16" / "infer.json", {"rows": [row], "executors": {
        "rows": [{"executor": "sequential", "ms_per_scene": 0.8},
                 {"executor": "batched", "error": "ExecutorError: does not run under autocast"}],
        "auto": "sequential", "fastest": "sequential"}})
    assert summary_main([str(tmp_path), "1"]) == 1  # strict: training was not measured
    record = json.loads((tmp_path / "summary.json").read_text())
    assert record["goals"] == {"inference": True, "training": None}
    assert record["tests"] == {"passed": 6, "failed": 1, "skipped": 2}
    assert any(r[0] == "step train" and "FAILED (exit 124)" in r[1] for r in record["rows"])
    assert any(r[0] == "infer_bf16: executor batched" and r[1] == "not run" for r in record["rows"])
    train = {"layout": "single", "label": "1 process", "samples_per_s": 850.0, "min": 800, "max": 900}
    _write(tmp_path / "train_bf16" / "train.json", {"rows": [train]})
    assert summary_main([str(tmp_path), "0"]) == 0  # not strict: reported, not failed
    assert json.loads((tmp_path / "summary.json").read_text())["goals"]["training"] is False


def test_paper_script_plans_the_epochs_that_fit_and_refuses_without_a_gpu(capsys) -> None:  # noqa: ANN001
    from launch.experiments.gpu_paper import PAPER_EPOCHS, Plan, main

    plan = Plan("w", "v1.0-trainval", 12000, 480.0, rates={"parallelnet": 1000.0, "mtp": 3000.0})
    plan.fit_epochs()  # 210 s of training: 12 s + 4 s an epoch
    assert plan.epochs == {"parallelnet": 13, "mtp": 13} and plan.train_s("parallelnet") == 156.0
    plan.rates = {"parallelnet": 10.0, "mtp": 30.0}
    plan.fit_epochs()
    assert plan.epochs["parallelnet"] == 1  # never none
    plan.rates = {"parallelnet": 1e6, "mtp": 3e6}
    plan.fit_epochs()
    assert plan.epochs["mtp"] == PAPER_EPOCHS  # never more than the paper's
    assert main(["--dry-run", "--world", "/nonexistent", "--train-samples", "12000"]) == 0
    assert "of 20 epochs" in capsys.readouterr().out
    assert main(["--world", "/nonexistent"]) == 2  # no GPU here
    assert "no CUDA device" in capsys.readouterr().err
