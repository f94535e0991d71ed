"""Training survives the cluster: stop signals, a killed launcher, step checkpoints, a damaged checkpoint,
a failed write. Real processes (``parallelnet train``, ``--nproc 2``, torchrun), real signals, explicit
timeouts; every run must end at what one uninterrupted run trained (``reference``, one process): the same
per-step losses and final parameters (to 1e-4 / 1e-5 across layouts, equal thread counts: 1 a rank).

The runs are the tiny preset on the session's raster cache with 48 training samples (6 steps an epoch, 2
epochs) and a step checkpoint every 2 steps; a signal is sent once the run logged step ``AT`` (a step of
the first epoch), so the stop lands mid-epoch.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from launch.training import TrainError
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.ranks import PREEMPTED_EXIT, STOP_GRACE_S
from tests.settings import ROOT, run_command, subprocess_env, tiny_run_args

STEPS = 12  # 2 epochs of 6 steps
AT = 3  # the step after which a signal is sent
EVERY = 2  # train.checkpoint_every
RUN_TIMEOUT_S = 200
SETS = ("data.max_train_samples=48", f"train.checkpoint_every={EVERY}")
CLI = [sys.executable, "-m", "launch.cli", "train"]
TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
            "--max-restarts", "0", "--monitor-interval", "0.2", str(ROOT / "launch" / "train.py")]


def _args(world: Path, cache: Path, out: Path) -> list[str]:
    return tiny_run_args(world, cache, out, *SETS)


def _records(run: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


def _assert_same_training(run: Path, ref: Path) -> None:
    losses, want = _records(run, "train"), _records(ref, "train")
    assert [r["step"] for r in losses] == list(range(1, STEPS + 1)), "each step logged once"
    for a, b in zip(losses, want, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], abs=1e-4), f"loss at step {a['step']}"
    got, ref_ckpt = read_checkpoint(run / "last.pt"), read_checkpoint(ref / "last.pt")
    assert got["step"] == ref_ckpt["step"] == STEPS
    for name, value in ref_ckpt["model"].items():
        torch.testing.assert_close(got["model"][name], value, rtol=0, atol=1e-5, msg=name)


def _group_alive(pgid: int) -> list[str]:
    """Processes of the process group ``pgid`` that still run (zombies, dead, do not count)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(stat.parent.name)
    return alive


def _gone_within(pgid: int, seconds: float) -> list[str]:
    """The processes of ``pgid`` still running ``seconds`` from now (polled, so usually at once)."""
    deadline = time.monotonic() + seconds
    while _group_alive(pgid) and time.monotonic() < deadline:
        time.sleep(0.05)
    return _group_alive(pgid)


def _snapshot(run: Path) -> dict[str, tuple[int, int]]:
    return {f.name: (f.stat().st_mtime_ns, f.stat().st_size) for f in run.iterdir()}


def _start(cmd: list[str], preexec: Callable[[], None] | None = None) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, preexec_fn=preexec)


def _wait_for_step(proc: subprocess.Popen[str], run: Path, step: int,
                   timeout_s: float = RUN_TIMEOUT_S) -> None:
    """Until the run logged ``step`` (the job is killed and the test fails if it ends or hangs first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        if (run / "metrics.jsonl").is_file() and any(r["step"] >= step for r in _records(run, "train")):
            return
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    pytest.fail(f"the run ended or hung before step {step}:\n{proc.communicate()[1][-3000:]}")


def _finish(proc: subprocess.Popen[str], timeout_s: float) -> str:
    try:
        return proc.communicate(timeout=timeout_s)[1]
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail(f"still running {timeout_s:.0f} s after the signal:\n{proc.communicate()[1][-3000:]}")


def _train(cmd: list[str], expect: int = 0) -> str:
    proc = run_command(cmd, RUN_TIMEOUT_S)
    assert proc.returncode == expect, proc.stderr[-3000:]
    return proc.stderr


@pytest.fixture(scope="module")
def reference(mini_world: Path, quick_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The uninterrupted run, one process."""
    out = tmp_path_factory.mktemp("preemption") / "reference"
    _train([*CLI, *_args(mini_world, quick_cache, out)])
    return out


def _stopped_by_sigterm(proc: subprocess.Popen[str], run: Path) -> tuple[float, str]:
    """SIGTERM once step ``AT`` is logged, a second one while it stops; -> (seconds to exit, stderr)."""
    _wait_for_step(proc, run, AT)
    t_signal, t0 = time.time(), time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    time.sleep(0.2)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)  # during the checkpoint: changes nothing
    stderr = _finish(proc, STOP_GRACE_S + 30)
    took = time.monotonic() - t0
    after = _snapshot(run)
    # the ranks exited before the launcher returned (it reports their statuses); its multiprocessing
    # helpers (the forkserver, the resource tracker) exit when the launcher's pipes to them close
    assert _gone_within(proc.pid, 5.0) == [], "a process of the job outlived it"
    last = read_checkpoint(run / "last.pt")
    assert (run / "last.pt").stat().st_mtime > t_signal, "no last.pt written after the signal"
    assert AT <= last["step"] < STEPS and last["sampler"]["batch"] > 0, "stopped mid-epoch"
    stop = _records(run, "stop")
    assert stop == [{**stop[0], "step": last["step"], "reason": "preempted", "signal": "SIGTERM",
                     "resumable": True}], stop
    time.sleep(1.0)
    assert _snapshot(run) == after, "the run folder changed after the job exited"
    assert not list(run.glob(".*.tmp")), "a temporary file was left"
    return took, stderr


@pytest.mark.timeout(300)
def test_sigterm_to_nproc_2_stops_at_a_step_and_resumes_to_the_uninterrupted_run(
    mini_world: Path, quick_cache: Path, reference: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    proc = _start([*CLI, *_args(mini_world, quick_cache, run), "--nproc", "2"])
    took, stderr = _stopped_by_sigterm(proc, run)
    assert proc.returncode == PREEMPTED_EXIT, stderr
    assert took < STOP_GRACE_S, f"{took:.1f} s from the signal to the exit"
    assert "preempted, resumable" in stderr and "--resume" in stderr
    _train([*CLI, "--out", str(run), "--resume", "--nproc", "2"])
    _assert_same_training(run, reference)
    launches = _records(run, "launch")
    assert [r["launcher"] for r in launches] == ["--nproc 2", "--nproc 2"]
    assert all(r["world_size"] == 2 and "2 rank" in r["layout"] and r["host"] and "--nproc 2" in r["command"]
               for r in launches)


@pytest.mark.timeout(300)
def test_sigterm_to_the_torchrun_agent_stops_its_ranks_at_a_step_and_resumes(
    mini_world: Path, quick_cache: Path, reference: Path, tmp_path: Path
) -> None:
    """torchrun's agent forwards SIGTERM to its workers: they stop as under ``--nproc`` (the agent itself
    exits 1, its own SignalException); resumed in one process, another layout, the run ends the same."""
    run = tmp_path / "run"
    proc = _start([*TORCHRUN, *_args(mini_world, quick_cache, run)])
    took, stderr = _stopped_by_sigterm(proc, run)
    assert proc.returncode != 0 and "stopped: preempted by SIGTERM" in stderr, stderr
    assert took < STOP_GRACE_S + 5, f"{took:.1f} s from the signal to the exit"
    assert _records(run, "launch")[0]["launcher"] == "torchrun"
    _train([*CLI, "--out", str(run), "--resume"])
    _assert_same_training(run, reference)


@pytest.fixture(scope="module")
def killed(mini_world: Path, quick_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``--nproc 2`` whose launcher alone is SIGKILLed after step 5 (step checkpoints at steps 2 and 4): its
    ranks must stop, and write nothing more, without it (read-only: copy it)."""
    run = tmp_path_factory.mktemp("killed") / "run"
    proc = _start([*CLI, *_args(mini_world, quick_cache, run), "--nproc", "2"])
    _wait_for_step(proc, run, 5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    alive = _gone_within(proc.pid, 10.0)
    before = _snapshot(run)
    time.sleep(2.0)
    changed = _snapshot(run) != before
    for pid in _group_alive(proc.pid):  # never outlive the session, whatever the test says
        os.kill(int(pid), signal.SIGKILL)
    (run.parent / "after-the-launcher.json").write_text(json.dumps({"alive": alive, "changed": changed}))
    return run


def test_a_sigkilled_launcher_takes_its_ranks_with_it(killed: Path) -> None:
    after = json.loads((killed.parent / "after-the-launcher.json").read_text())
    assert after["alive"] == [], "ranks outlived their launcher"
    assert not after["changed"], "a rank wrote into the run folder after its launcher died"


def _copy(run: Path, to: Path) -> Path:
    shutil.copytree(run, to)
    return to


@pytest.mark.timeout(300)
def test_sigkill_between_step_checkpoints_and_a_failed_write_then_resume_from_the_newest(
    killed: Path, reference: Path, tmp_path: Path
) -> None:
    """The newest step checkpoint and the one before it survive the SIGKILL; a resume (one process, another
    layout) whose writes fail (a 1 MB file size limit in the child: EFBIG) ends in one line naming the
    file, exit 2, with ``last.pt`` untouched; the next resume continues from the newest checkpoint to the
    uninterrupted run."""
    run = _copy(killed, tmp_path / "run")
    last, older = read_checkpoint(run / "last.pt"), read_checkpoint(run / "last.prev.pt")
    assert last["step"] >= 4 and last["step"] - older["step"] == EVERY, (last["step"], older["step"])
    before = (run / "last.pt").read_bytes()

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (2**20, 2**20))

    proc = _start([*CLI, "--out", str(run), "--resume"], preexec=limit)
    stderr = _finish(proc, RUN_TIMEOUT_S)
    assert proc.returncode == 2, stderr
    lines = [x for x in stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: cannot write {run}/"), stderr
    assert "File too large (EFBIG)" in lines[0] and "ulimit -f" in lines[0] and "--resume" in lines[0]
    assert (run / "last.pt").read_bytes() == before, "the failed write touched last.pt"
    assert not list(run.glob(".*.tmp")), "a temporary file was left"
    _train([*CLI, "--out", str(run), "--resume"])
    _assert_same_training(run, reference)


@pytest.mark.timeout(300)
def test_a_truncated_newest_checkpoint_falls_back_to_the_older_one(
    killed: Path, reference: Path, tmp_path: Path
) -> None:
    run = _copy(killed, tmp_path / "run")
    with open(run / "last.pt", "r+b") as f:
        f.truncate((run / "last.pt").stat().st_size // 2)
    older = read_checkpoint(run / "last.prev.pt")["step"]
    stderr = _train([*CLI, "--out", str(run), "--resume"])
    warnings = [x for x in stderr.splitlines() if x.startswith("warning:")]
    assert len(warnings) == 1 and f"{run}/last.pt" in warnings[0] and f"{run}/last.prev.pt" in warnings[0]
    assert f"(step {older})" in warnings[0], warnings
    _assert_same_training(run, reference)


def test_a_job_that_cannot_fit_in_memory_is_refused_before_any_rank_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from launch.config import load_config
    from launch.training import resources
    from launch.training.trainer import train

    cfg = load_config("quick", ["train.device=cpu"])
    need = resources.rank_memory_mb(cfg, 64)
    assert 400 < resources.rank_memory_mb(cfg, 2) < 2000, "a quick-preset rank is about 650 MB"
    monkeypatch.setattr(resources, "available_memory_mb", lambda: 10 * need)
    monkeypatch.setattr("launch.training.trainer.check_data", lambda cfg: None)
    with pytest.raises(TrainError, match=r"--nproc 64: a rank .* needs about .* --nproc (9|10) or fewer"):
        train(cfg, tmp_path / "run", nproc=64)
    assert not (tmp_path / "run").exists()
