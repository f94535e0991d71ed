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
    end = next(i for i, line in enumerate(lines) if line.startswith("total"))
    steps = {line.split()[0]: int(line.split()[1].rstrip("s")) for line in lines[1:end]}
    assert list(steps) == ["env", "tests", "infer", "train", "summary"]
    assert sum(steps.values()) <= 420 and f"{sum(steps.values())}s" in lines[end]
    cap = int(lines[end].split("each test capped at ")[1].rstrip("s)"))
    assert cap < steps["tests"]  # a test that hangs is cut before its step is, so the names before it show
    assert "2 and 4 ranks sharing it" in res.stdout and "1-rank NCCL step" in res.stdout
    figures = "\n".join(lines[end + 1:])  # what each figure means
    for phrase in ("compute only", "TF32", "one GPU cannot show", "batched"):
        assert phrase in res.stdout, phrase
    assert figures.startswith("figures:") and "NCCL point-to-point" in figures


def test_the_check_runs_its_tests_verbose_and_capped_and_measures_batched_in_fp32() -> None:
    text = SCRIPT.read_text()
    tests_line = next(line for line in text.splitlines() if line.startswith("step tests"))
    assert " -v " in tests_line and '--timeout="$TEST_CAP"' in tests_line  # names as they start, a cap
    infer_line = next(line for line in text.splitlines() if line.startswith("step infer"))
    fp32 = infer_line.split("&&")[1]
    assert "infer_fp32" in fp32 and "--skip-executors" not in fp32  # fp32 is where batched runs
    assert "<<'EOF'" not in text and "python3 -" not in text  # no Python heredoc: shell sequences commands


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
    assert any("compute only" in n for n in record["notes"]) and any("TF32" in n for n in record["notes"])
    train = {"layout": "single", "label": "1 process", "samples_per_s": 850.0, "min": 800, "max": 900}
    _write(tmp_path / "train_bf16" / "train.json", {"rows": [train]})
    assert summary_main([str(tmp_path), "0"]) == 0  # not strict: reported, not failed
    assert json.loads((tmp_path / "summary.json").read_text())["goals"]["training"] is False


def test_paper_script_plans_the_epochs_that_fit_and_refuses_without_a_gpu(capsys) -> None:  # noqa: ANN001
    from launch.experiments.gpu_paper import PAPER_EPOCHS, Plan, main

    plan = Plan("w", "v1.0-trainval", 12000, 480.0, rates={"parallelnet": 1000.0, "mtp": 3000.0})
    plan.fit_epochs()  # 210 s less 2 x 15 s of start-up: 12 s + 4 s an epoch, each + 3 s of validation
    assert plan.epochs == {"parallelnet": 8, "mtp": 8} and plan.train_s("parallelnet") == 8 * 15 + 15
    # the step budget of the time a training is given: exactly its epochs' steps for its planned time,
    # fewer when it is given less (start-up, validation and checkpoints are not steps)
    assert plan.step_budget("parallelnet", plan.train_s("parallelnet")) == 8 * 12000 // 100
    assert plan.step_budget("parallelnet", 60.0) == (60 - 15 - 24) * 1000 // 100
    assert plan.step_budget("mtp", 1.0) == 1
    plan.rates = {"parallelnet": 10.0, "mtp": 30.0}
    plan.fit_epochs()
    assert plan.epochs["parallelnet"] == 1  # never none
    plan.rates = {"parallelnet": 1e6, "mtp": 3e6}
    plan.fit_epochs()
    assert plan.epochs["mtp"] == PAPER_EPOCHS  # never more than the paper's
    assert main(["--dry-run", "--world", "/nonexistent", "--train-samples", "12000"]) == 0
    assert "of 20 epochs" in capsys.readouterr().out
    assert main(["--world", "/nonexistent"]) == 2  # no GPU here
    script = (ROOT / "launch" / "gpu_paper.sh").read_text()
    assert '--scratch "${SCRATCH:-/tmp/parallelnet-gpu-paper}"' in script  # checkpoints never under OUT
    assert "no CUDA device" in capsys.readouterr().err


def _wheel(folder: Path, name: str, version: str, requires: list[str]) -> Path:
    import zipfile

    path = folder / f"{name}-{version}-py3-none-any.whl"
    meta = "Metadata-Version: 2.1\nName: {n}\nVersion: {v}\n{r}".format(
        n=name, v=version, r="".join(f"Requires-Dist: {r}\n" for r in requires))
    with zipfile.ZipFile(path, "w") as z:
        z.writestr(f"{name}-{version}.dist-info/METADATA", meta)
    return path


def test_the_bundle_check_finds_every_requirement_the_node_cannot_meet(tmp_path: Path) -> None:
    """launch/benchmarks/offline_node.py (what gpu_bundle.sh runs on the downloaded wheels): a requirement
    is met by the image, by another carried wheel at a satisfying version, or by a known reason; markers
    for other platforms and extras are not requirements."""
    from launch.benchmarks.offline_node import unmet_requirements

    _wheel(tmp_path, "devkit", "1.0", ["numpy<2", "shapely~=2.0.3", "fire", "gone>=1",
                                       "pywin32; sys_platform == 'win32'", "pytest; extra == 'test'"])
    _wheel(tmp_path, "shapely", "2.1.0", ["numpy>=1.14"])
    bad = unmet_requirements(tmp_path, "3.12", image={"numpy"}, not_carried={"fire": "scripts only"})
    assert sorted(b.split(":")[1].strip() for b in bad) == [
        "gone>=1 is neither in the image nor carried",
        "shapely~=2.0.3 but shapely-2.1.0-py3-none-any.whl is carried"]
    _wheel(tmp_path, "gone", "1.2", [])
    (tmp_path / "shapely-2.1.0-py3-none-any.whl").unlink()
    _wheel(tmp_path, "shapely", "2.0.7", [])
    assert unmet_requirements(tmp_path, "3.12", image={"numpy"}, not_carried={"fire": "scripts only"}) == []


def test_the_world_check_and_the_travel_size(tmp_path: Path) -> None:
    from launch.benchmarks.offline_node import main, tree_bytes, world_problem

    assert "holds no world" in (world_problem(tmp_path) or "")
    _write(tmp_path / "world.json", {"arguments": {"preset": "small", "seed": 0}})
    assert "--preset mini --seed 0" in (world_problem(tmp_path) or "")
    _write(tmp_path / "world.json", {"arguments": {"preset": "mini", "seed": 0}})
    assert world_problem(tmp_path) is None and main(["world", str(tmp_path)]) == 0
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "a.bin").write_bytes(b"x" * 1000)
    assert tree_bytes([str(tmp_path / "sub")]) == 1000
    assert main(["bogus"]) == 2


def test_the_bundle_print_needs_its_wheels_and_names_the_optional_world(tmp_path: Path) -> None:
    """``gpu_bundle.sh --print`` on a clone without ``.whl/`` fails in one line saying what to run; the
    command it prints unpacks the world only when one was packed (the check does not need it)."""
    text = (ROOT / "launch" / "gpu_bundle.sh").read_text()
    assert "<<'EOF'" not in text and "pip._vendor" not in text
    assert "if [ -f .offline/mini-world.tar.gz ]" in text
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=60)
    for f in ("launch/gpu_bundle.sh", "launch/offline_image.sh", "launch/benchmarks/offline_node.py"):
        (clone / f).write_text((ROOT / f).read_text())  # this checkout's scripts, committed or not
    res = subprocess.run(["bash", "launch/gpu_bundle.sh", "--print"], cwd=clone, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 1 and "no .whl" in res.stderr and len(res.stderr.strip().splitlines()) == 1
