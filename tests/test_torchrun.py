"""The real torchrun: an elastic restart after a killed rank, and two "nodes" on one machine.

Both run ``launch/train.py`` (the README's commands) on the session's mini world from its raster cache with
the session's tiny run settings (``tests.settings.tiny_run_args``), and both must reach what that run
trained in one process (``tests/conftest.py: tiny_run``): the same per-step losses and final parameters
(to 1e-5; equal thread counts, 1 a rank). torchrun's own timeouts are explicit (``--rdzv-conf join_timeout``,
``dist.timeout_s``), and every subprocess has a wall-clock limit under the pytest timeout.

The restart test once failed now and then with "Connection refused": torchrun's agent keeps its TCP store
across attempts, and a restarted rank could read a dead rank's gloo address from it before its peer wrote
the new one. ``parallel_backbones.distributed.init_distributed`` now keys every attempt's process groups
under their own prefix (``elastic_store_prefix``); ``--max-restarts 1`` here allows exactly the one restart
the kill needs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
import torch

from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.distributed import free_port
from tests.settings import ROOT, TINY_PRESET, TINY_RUN_STEPS, repo_pythonpath, tiny_run_args

TORCHRUN = [sys.executable, "-m", "torch.distributed.run"]
# one node, two ranks, exactly the one restart a killed rank needs
STANDALONE = [*TORCHRUN, "--standalone", "--nproc-per-node", "2", "--max-restarts", "1"]
STANDALONE += ["--monitor-interval", "0.2"]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": repo_pythonpath(), "OMP_NUM_THREADS": "1"}


def _train_losses(run: Path) -> list[tuple[int, float]]:
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [(r["step"], r["loss"]) for r in records if r["kind"] == "train"]


def _assert_same_training(run: Path, ref: Path) -> None:
    losses, ref_losses = _train_losses(run), _train_losses(ref)
    assert [s for s, _ in losses] == list(range(1, TINY_RUN_STEPS + 1)), "each step logged once"
    for (step, a), (_, b) in zip(losses, ref_losses, strict=True):
        assert a == pytest.approx(b, abs=1e-4), f"loss at step {step}"
    got, want = read_checkpoint(run / "last.pt"), read_checkpoint(ref / "last.pt")
    assert got["step"] == want["step"] == TINY_RUN_STEPS
    assert set(got["model"]) == set(want["model"])
    for name, value in want["model"].items():
        torch.testing.assert_close(got["model"][name], value, rtol=0, atol=1e-5, msg=name)


def _tail(text: str) -> str:
    return text[-4000:]


@pytest.mark.timeout(120)
def test_a_restarted_rank_never_reads_the_dead_attempts_addresses(tmp_path: Path) -> None:
    """The cause of the old "Connection refused": on the restart, rank 1 asks the agent's store for rank 0's
    gloo address while rank 0 is still starting (``tests/torchrun_rendezvous.py`` makes rank 0 join 3 s
    after rank 1); the store still holds the killed attempt's address. With a key space per attempt, rank 1
    waits for the new one."""
    cmd = [*STANDALONE, str(ROOT / "tests" / "torchrun_rendezvous.py"), str(tmp_path)]
    proc = subprocess.run(cmd, env=_env(), cwd=tmp_path, capture_output=True, text=True, timeout=100)
    assert proc.returncode == 0, _tail(proc.stdout) + _tail(proc.stderr)
    assert sorted(p.name for p in tmp_path.glob("attempt*")) == ["attempt1.rank0", "attempt1.rank1"]
    assert "Connection refused" not in proc.stderr


@pytest.mark.timeout(170)
def test_torchrun_restarts_a_killed_rank_and_resumes_to_the_uninterrupted_result(
    mini_world: Path, quick_cache: Path, tiny_run: Path, tmp_path: Path
) -> None:
    """Rank 1 is SIGKILLed entering step 4 (epoch 2); torchrun's agent restarts both ranks once, and
    ``launch/train.py`` resumes from the epoch-1 ``last.pt`` to the uninterrupted run. No ``--out``: every
    rank of both attempts writes the one default folder ``runs/<config>-<time>`` (the time the first rank
    picked, agreed in the agent's store), so the restart resumes there instead of starting over elsewhere.

    Step 4, not 3: rank 0 writes the epoch-1 ``last.pt`` after the checkpoint gather, while rank 1 already
    starts step 3, so a kill entering step 3 may stop rank 0 before the file exists (the restart then finds
    no checkpoint; see docs/distributed.md). Step 3's exchange with rank 0 proves the file was written."""
    marker = tmp_path / "killed"
    cmd = [
        *STANDALONE,
        str(ROOT / "tests" / "torchrun_fault.py"),
        "--kill-rank",
        "1",
        "--kill-at-step",
        "4",
        "--marker",
        str(marker),
        "--record",
        str(tmp_path / "record"),
        "--",
        *tiny_run_args(mini_world, quick_cache, None),
    ]
    proc = subprocess.run(cmd, env=_env(), cwd=tmp_path, capture_output=True, text=True, timeout=150)
    assert proc.returncode == 0, _tail(proc.stdout) + _tail(proc.stderr)
    assert marker.read_text().startswith("rank 1 killed at its training step 4"), "the kill never happened"
    # the restart resumed: each rank of attempt 1 loaded last.pt and trained the 2 remaining steps only
    # (a fresh start would train the same losses from step 1)
    record = {p.name: p.read_text().split() for p in (tmp_path / "record").iterdir()}
    assert record["attempt0.rank0"][:3] == ["step"] * 3 and record["attempt0.rank1"] == ["step"] * 3, record
    assert record["attempt1.rank0"] == record["attempt1.rank1"] == ["load", "step", "step"], record
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 1 and folders[0].name.startswith(f"{TINY_PRESET}-"), folders
    out = folders[0]
    assert not list(out.glob("*.tmp")), "a temporary file was left behind"
    _assert_same_training(out, tiny_run)


@pytest.mark.timeout(170)
def test_two_torchrun_nodes_on_one_machine_train_what_one_process_trains(
    mini_world: Path, quick_cache: Path, tiny_run: Path, tmp_path: Path
) -> None:
    """``torchrun --nnodes 2`` twice, one rank each, meeting at a c10d rendezvous on localhost."""
    out = tmp_path / "run"
    rendezvous = [
        "--nnodes",
        "2",
        "--nproc-per-node",
        "1",
        "--rdzv-backend",
        "c10d",
        "--rdzv-endpoint",
        f"127.0.0.1:{free_port()}",
        "--rdzv-id",
        f"two-nodes-{uuid.uuid4().hex[:8]}",
        "--rdzv-conf",
        "join_timeout=60",
        "--max-restarts",
        "0",
    ]
    train = [str(ROOT / "launch" / "train.py"), *tiny_run_args(mini_world, quick_cache, out)]
    cmd = [*TORCHRUN, *rendezvous, *train]
    logs = [tmp_path / f"node{i}.log" for i in range(2)]
    handles = [log.open("w") for log in logs]
    nodes = [
        subprocess.Popen(cmd, env=_env(), cwd=tmp_path, stdout=h, stderr=subprocess.STDOUT) for h in handles
    ]
    try:
        codes = [node.wait(timeout=150) for node in nodes]
    finally:
        for node in nodes:
            if node.poll() is None:
                node.kill()
                node.wait()
        for h in handles:
            h.close()
    assert codes == [0, 0], "\n".join(_tail(log.read_text()) for log in logs)
    _assert_same_training(out, tiny_run)
