"""TensorBoard beside ``metrics.jsonl``: the writer's event file holds the same records as scalars
(``tensorboard --logdir runs`` shows the curves), a resumed run hides what it trains again, and
``train.tensorboard=false`` writes none."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from launch import runs
from launch.config import load_config
from launch.training.trainer import train
from tests.test_train import TensorSet

TINY = ["raster.image_size=32", 'model.branch_layers=["drivable+lane", "agents"]', "train.epochs=3"]


def _scalars(run: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run folder's event files, as TensorBoard reads them (purged steps hidden)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _records(run: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, runs.metrics_file(run).read_text().splitlines()) if r["kind"] == kind]


@pytest.mark.timeout(300)
def test_event_file_holds_the_records_and_survives_a_resume(tmp_path: Path) -> None:
    train_set, val_set = TensorSet(16, 2, 0), TensorSet(8, 2, 1)
    run = tmp_path / "run"
    train(load_config("tiny", [*TINY, "train.max_steps=3"]), run, train_set, val_set)
    assert len(runs.event_files(run)) == 1
    train(load_config("tiny", TINY), run, train_set, val_set, resume=True)  # steps 4-6, then 3 epochs done
    scalars = _scalars(run)
    train_records, val_records = _records(run, "train"), _records(run, "val")
    assert [r["step"] for r in train_records] == [1, 2, 3, 4, 5, 6]
    for key in ("loss", "lr", "samples_per_s"):
        got = scalars[f"train/{key}"]
        assert [s for s, _ in got] == [r["step"] for r in train_records], key  # each step once
        assert [v for _, v in got] == pytest.approx([r[key] for r in train_records], rel=1e-6), key
    got = scalars["val/minADE_5"]
    assert [s for s, _ in got] == [r["step"] for r in val_records]
    assert [v for _, v in got] == pytest.approx([r["minADE_5"] for r in val_records], rel=1e-6)


def test_tensorboard_off_writes_no_event_file(tmp_path: Path) -> None:
    run = tmp_path / "run"
    train(load_config("tiny", [*TINY, "train.epochs=1", "train.tensorboard=false"]), run, TensorSet(8, 2, 0),
          TensorSet(8, 2, 1))
    assert runs.event_files(run) == [] and _records(run, "train")
