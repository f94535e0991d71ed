"""One run, two layouts: `parallelnet train` under --nproc 1 and --nproc 2 behaves the same way.

Through the command line on the mini world's cache (real gloo processes for --nproc 2): the session's
tiny run in one process and over two ranks (tests/conftest.py) log the same losses step for step, choose
the same best checkpoint by the same validation loss (with ``loss.fallback=random``, whose training draws
must not leak into validation) and end at the same parameters; a run resumed at ``train.max_steps`` trains
no further step. (A damaged ``last.pt`` gives the same one-line error in both layouts:
tests/test_cli_errors.py.)
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from launch.cli import main
from parallel_backbones.checkpoint import read_checkpoint
from tests.settings import TINY_RUN_STEPS, tiny_run_args


def _records(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_two_ranks_train_validate_and_select_what_one_process_does(
    tiny_run: Path, tiny_run_2rank: Path
) -> None:
    train1, train2 = _records(tiny_run, "train"), _records(tiny_run_2rank, "train")
    assert [r["step"] for r in train1] == [r["step"] for r in train2] == list(range(1, TINY_RUN_STEPS + 1))
    for a, b in zip(train1, train2, strict=True):
        assert b["loss"] == pytest.approx(a["loss"], abs=1e-5), a["step"]
    val1, val2 = _records(tiny_run, "val"), _records(tiny_run_2rank, "val")
    assert [r["step"] for r in val1] == [r["step"] for r in val2] == [2, 4]
    for a, b in zip(val1, val2, strict=True):
        assert b["val_loss"] == pytest.approx(a["val_loss"], abs=1e-5)
        assert b["minADE_5"] == pytest.approx(a["minADE_5"], abs=1e-5)
    best1, best2 = read_checkpoint(tiny_run / "best.pt"), read_checkpoint(tiny_run_2rank / "best.pt")
    assert best1["extra"]["selected_on"] == best2["extra"]["selected_on"] == "mini_val"  # selection ran
    assert best2["step"] == best1["step"] == min(val1, key=lambda r: r["val_loss"])["step"]
    assert best2["extra"]["best_value"] == pytest.approx(best1["extra"]["best_value"], abs=1e-5)
    last1, last2 = read_checkpoint(tiny_run / "last.pt"), read_checkpoint(tiny_run_2rank / "last.pt")
    assert last1["step"] == last2["step"] == TINY_RUN_STEPS and set(last1["model"]) == set(last2["model"])
    for name, value in last1["model"].items():
        torch.testing.assert_close(last2["model"][name], value, rtol=0, atol=1e-5, msg=name)


@pytest.mark.timeout(300)
def test_resume_at_max_steps_trains_no_further_step_under_nproc_2(
    mini_world: Path, quick_cache: Path, tiny_run_2rank: Path, copy_run
) -> None:  # noqa: ANN001
    """More epochs than the run has, but ``--max-steps`` at the step it reached: nothing more is trained."""
    run = copy_run(tiny_run_2rank)
    before = (run / "metrics.jsonl").read_text()
    argv = ["train", *tiny_run_args(mini_world, quick_cache, run), "--epochs", "3",
            "--max-steps", str(TINY_RUN_STEPS), "--nproc", "2", "--resume"]
    assert main(argv) == 0
    assert read_checkpoint(run / "last.pt")["step"] == TINY_RUN_STEPS
    steps = [r["step"] for r in _records(run, "train")]
    assert steps == list(range(1, TINY_RUN_STEPS + 1)), "a step past max_steps was trained"
    after = (run / "metrics.jsonl").read_text()
    assert after.startswith(before), "a record of the run was changed"
    added = [json.loads(line) for line in after[len(before):].splitlines()]
    assert [(r["kind"], r["step"]) for r in added] == [("launch", TINY_RUN_STEPS)], added  # this start only


@pytest.mark.timeout(300)
def test_the_same_nproc_2_command_trains_the_same_losses_again(
    mini_world: Path, quick_cache: Path, tiny_run_2rank: Path, tmp_path: Path
) -> None:
    """The session's 2-rank command once more, into another folder: the same losses and validation step
    for step, exactly (the memory format is a rule, not a timing taken at start)."""
    again = tmp_path / "again"
    assert main(["train", *tiny_run_args(mini_world, quick_cache, again), "--nproc", "2"]) == 0
    for kind, key in (("train", "loss"), ("val", "val_loss")):
        assert [r[key] for r in _records(again, kind)] == [r[key] for r in _records(tiny_run_2rank, kind)]
    assert (again / "config.toml").read_text() == (tiny_run_2rank / "config.toml").read_text()
