"""One run, two layouts: `parallelnet train` under --nproc 1 and --nproc 2 behaves the same way.

Through the command line on the mini world (real gloo processes for --nproc 2): a run resumed at
``train.max_steps`` trains no further step, the best checkpoint is chosen by the same validation loss
(with ``loss.fallback=random``, whose training draws must not leak into validation), and a damaged
``last.pt`` gives the same one-line error in both layouts.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from launch.cli import main

PG_TIMEOUT_S = 30


def _argv(mini_world: Path, out: Path, nproc: int, *extra: str) -> list[str]:
    sets = [
        "raster.image_size=32",
        "data.max_train_samples=24",
        "data.max_val_samples=8",
        "model.width_mult=0.25",
        "model.hidden=16",
        "model.fusion_dim=16",
        "model.fusion_heads=2",
        "model.num_modes=3",
        "model.num_branch_modes=2",
        "loss.aux_weight=0.5",
        "loss.fallback=random",
        "train.batch_size=8",
        "train.epochs=2",
        "train.log_every=1",
        "train.threads=1",
        "train.progress=false",
        "train.device=cpu",
        "gpu.channels_last=off",  # auto is timed: runs compared for equality must not measure
        f"dist.timeout_s={PG_TIMEOUT_S}",
    ]
    argv = ["train", "--config", "quick", "--dataroot", str(mini_world), "--version", "v1.0-mini"]
    argv += ["--out", str(out), "--nproc", str(nproc), "--max-steps", "4", *extra]
    for s in sets:
        argv += ["--set", s]
    return argv


def _records(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


@pytest.fixture(scope="module")
def two_rank_run(tmp_path_factory: pytest.TempPathFactory, mini_world: Path) -> Path:
    """--nproc 2, stopped by max_steps=4 in the middle of epoch 2 (3 steps an epoch)."""
    out = tmp_path_factory.mktemp("layouts") / "np2"
    assert main(_argv(mini_world, out, 2)) == 0
    return out


@pytest.mark.timeout(300)
def test_resume_at_max_steps_trains_no_further_step_under_nproc_2(
    tmp_path: Path, mini_world: Path, two_rank_run: Path
) -> None:
    run = tmp_path / "run"
    shutil.copytree(two_rank_run, run)
    before = (run / "metrics.jsonl").read_text()
    assert [r["step"] for r in _records(run, "train")] == [1, 2, 3, 4]
    assert main(_argv(mini_world, run, 2, "--resume")) == 0
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 4
    assert [r["step"] for r in _records(run, "train")] == [1, 2, 3, 4], "a step past max_steps was trained"
    assert (run / "metrics.jsonl").read_text() == before


@pytest.mark.timeout(300)
def test_best_checkpoint_chosen_by_the_same_validation_loss_under_nproc_1_and_2(
    tmp_path: Path, mini_world: Path, two_rank_run: Path
) -> None:
    one = tmp_path / "np1"
    assert main(_argv(mini_world, one, 1)) == 0
    val1, val2 = _records(one, "val"), _records(two_rank_run, "val")
    assert [r["step"] for r in val1] == [r["step"] for r in val2] == [3, 4]
    for a, b in zip(val1, val2, strict=True):
        assert b["val_loss"] == pytest.approx(a["val_loss"], abs=1e-5)
    best1 = torch.load(one / "best.pt", weights_only=True)
    best2 = torch.load(two_rank_run / "best.pt", weights_only=True)
    assert best2["step"] == best1["step"]
    assert best2["extra"]["best_value"] == pytest.approx(best1["extra"]["best_value"], abs=1e-5)


@pytest.mark.timeout(300)
def test_a_damaged_checkpoint_gives_the_same_one_line_error_under_nproc_1_and_2(
    tmp_path: Path, mini_world: Path, two_rank_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(two_rank_run / "config.toml", run / "config.toml")
    (run / "metrics.jsonl").write_text("")
    (run / "last.pt").write_bytes(b"not a checkpoint")
    errors = []
    for nproc in (1, 2):
        capsys.readouterr()
        assert main(_argv(mini_world, run, nproc, "--resume")) == 2
        errors.append(capsys.readouterr().err.strip())
    assert errors[0] == errors[1], f"--nproc 1:\n{errors[0]}\n--nproc 2:\n{errors[1]}"
    assert len(errors[0].splitlines()) == 1, errors[0]
    assert "last.pt is not a readable checkpoint" in errors[0]
    assert not (run / "best.pt").exists() and (run / "metrics.jsonl").read_text() == ""
