"""The table files (launch/plans/paper.toml, study.toml): rows as data, read by launch/experiments/plans.py.

No training: what the files say, and that a broken file is refused with a line naming the problem.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from launch.experiments.plans import PAPER_FILE, builtin_plan, read_tables
from launch.experiments.study import STUDY_FILE, study_fields, study_plans


def test_the_study_labels_and_controls_come_from_the_config() -> None:
    fields = study_fields("study")
    assert fields == {"decoder": "select", "union": "20",
                      "layers": '"drivable+lane","lane+agents","drivable","agents"'}
    baselines = {r.name: r for r in next(p for p, _ in study_plans("study") if p.name == "baselines").rows}
    assert baselines["parallelnet-coverage"].label == "ParallelNet (select fusion, coverage readout 1 m)"
    assert baselines["parallelnet-coverage"].overrides == baselines["parallelnet"].overrides == []
    assert baselines["mtp-c20-minade"].overrides == [*baselines["mtp"].overrides, "model.num_candidates=20"]
    assert baselines["mtp-c20-minade"].readout == ["model.fusion_readout=minade"]
    assert [n for n, r in baselines.items() if r.baseline] == ["physics_oracle", "constant_velocity"]


def test_the_study_file_follows_another_config(tmp_path: Path) -> None:
    from launch.config import load_config, to_toml

    cfg = tmp_path / "two.toml"  # 2 branches of 3 hypotheses, the pma decoder
    cfg.write_text(to_toml(load_config("study", ['model.branch_layers=["drivable+lane","agents"]',
                                                 "model.num_branch_modes=3", "model.fusion_decoder=pma"])))
    rows = {r.name: r for p, _ in study_plans(str(cfg)) for r in p.rows}
    assert rows["mtp-c6"].label == "MTP (6 candidates)" and "mtp-c20" not in rows
    assert rows["parallelnet-minade"].label == "ParallelNet (pma fusion, minADE readout)"
    assert rows["parallelnet-history-branch"].overrides == [
        'model.branch_layers=["drivable+lane","agents","history"]']
    assert all(r.config == str(cfg) for r in rows.values() if not r.baseline)


def test_the_paper_tables_are_the_built_in_plans() -> None:
    assert [t["name"] for t in read_tables(PAPER_FILE)] == ["baselines", "loss", "layers"]
    layers = builtin_plan("layers", "quick")
    assert [r.name for r in layers.rows] == ["layers-234", "layers-124", "layers-123", "layers-1234"]
    assert all(r.config == "quick" for r in layers.rows)
    with pytest.raises(ValueError, match="built-in plans are baselines, loss, layers"):
        builtin_plan("nope")


@pytest.mark.parametrize(("change", "message"), [
    (('name = "mtp-minade"', 'name = "mtp"'), "a name of its own"),
    (('base = "mtp"', 'base = "nope"'), "no earlier row of its table"),
    (('{union} candidates)"', '{unions} candidates)"'), r"unknown field \{unions\}"),
    (('seeds = [0, 1, 2]', 'colour = "red"'), "unknown: \\['colour'\\]"),
])
def test_a_broken_study_file_is_refused_naming_the_problem(tmp_path: Path, change: tuple[str, str],
                                                           message: str) -> None:
    text = STUDY_FILE.read_text()
    assert change[0] in text
    (tmp_path / "study.toml").write_text(text.replace(*change, 1))
    with pytest.raises(ValueError, match=message):
        study_plans("study", tmp_path / "study.toml")
