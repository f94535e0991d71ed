"""Model selection that never looks at the reported split, the learning-rate schedule, early stopping,
checkpoint provenance in evaluations and compare's refusal, the seeded study plan, channels_last=auto."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from data.dataset import DataConfig
from launch.settings import GpuConfig, OptimConfig
from launch.training.gpu import channels_last_speedup, resolve_channels_last
from launch.training.trainer import train
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.config import ModelConfig
from parallel_backbones.model import ParallelNet
from tests.test_train import TensorSet, _lines, _tiny


def test_validation_split_is_never_the_reported_one_by_default() -> None:
    assert DataConfig(version="v1.0-trainval").splits() == ("train", "train_val")
    assert not DataConfig(version="v1.0-trainval").selects_on_reported_split()
    assert DataConfig(version="v1.0-trainval", val_split="val").selects_on_reported_split()
    # v1.0-mini has no third split: validation runs on mini_val, which then chooses nothing (see below)
    assert DataConfig(version="v1.0-mini").splits() == ("mini_train", "mini_val")
    assert DataConfig(version="v1.0-mini").selects_on_reported_split()


def test_cosine_schedule_with_warmup_is_a_function_of_the_step() -> None:
    o = OptimConfig(lr=1e-3, schedule="cosine", warmup_steps=10)
    assert o.lr_at(0, 110) == pytest.approx(1e-4) and o.lr_at(9, 110) == pytest.approx(1e-3)
    assert o.lr_at(60, 110) == pytest.approx(5e-4)  # half way through the cosine
    assert o.lr_at(110, 110) == pytest.approx(0.0, abs=1e-12) and o.lr_at(500, 110) == pytest.approx(0.0)
    assert all(o.lr_at(s, 110) >= o.lr_at(s + 1, 110) for s in range(10, 120))
    assert OptimConfig(lr=3e-4).lr_at(1234, 10) == 3e-4
    with pytest.raises(ValueError, match="optim.schedule"):
        OptimConfig(schedule="step").validate()


def test_cosine_run_resumes_exactly(tmp_path: Path) -> None:
    """max_steps cuts a cosine run without shortening its schedule: stop + resume = one run."""
    train_set, val_set = TensorSet(20, 2, 0), TensorSet(8, 2, 1)
    cos = ("optim.schedule=cosine", "optim.warmup_steps=2", "gpu.channels_last=off")
    train(_tiny(*cos), tmp_path / "a", train_set, val_set)
    train(_tiny(*cos, "train.max_steps=4"), tmp_path / "r", train_set, val_set)
    train(_tiny(*cos), tmp_path / "r", train_set, val_set, resume=True)
    a, r = _lines(tmp_path / "a", "train"), _lines(tmp_path / "r", "train")
    assert [x["loss"] for x in a] == [x["loss"] for x in r]
    assert [x["lr"] for x in a] == [x["lr"] for x in r]
    assert a[0]["lr"] == pytest.approx(0.5e-3) and a[-1]["lr"] < a[2]["lr"]


def test_no_selection_on_the_reported_split_and_patience(tmp_path: Path) -> None:
    train_set, val_set = TensorSet(20, 2, 0), TensorSet(8, 2, 1)
    # validating on the reported split: auto chooses nothing, best.pt is the latest epoch's weights
    reported = _tiny("data.val_split=val", "train.epochs=3", "gpu.channels_last=off")
    train(reported, tmp_path / "rep", train_set, val_set)
    best, last = read_checkpoint(tmp_path / "rep" / "best.pt"), read_checkpoint(tmp_path / "rep" / "last.pt")
    assert best["extra"]["selected_on"] is None and best["step"] == last["step"] == 9
    for k, v in best["model"].items():
        assert torch.equal(v, last["model"][k]), k
    # selecting on train_val: with lr 0 the weights stay as they are and only BatchNorm's running statistics
    # move (so the validation loss moves too); an untrained model misses every target, so its MissRate_5
    # stays 1.0 and never improves: patience 1 stops after epoch 1
    flat = _tiny("optim.lr=0", "train.epochs=6", "train.patience=1", "train.best_metric=MissRate_5",
                 "gpu.channels_last=off")
    res = train(flat, tmp_path / "pat", train_set, val_set)
    stops = _lines(tmp_path / "pat", "stop")
    assert res.epoch == 2 and len(_lines(tmp_path / "pat", "val")) == 2
    assert len(stops) == 1 and stops[0]["best_epoch"] == 0 and stops[0]["elapsed_s"] > 0
    sel = read_checkpoint(tmp_path / "pat" / "best.pt")
    assert sel["extra"]["selected_on"] == "train_val" and sel["epoch"] == 0
    again = train(flat, tmp_path / "pat", train_set, val_set, resume=True)
    assert again.step == res.step, "a run that patience stopped stays stopped"
    # branch-parallel (2 gloo ranks): only the writer validates, every rank stops with it
    two = train(flat, tmp_path / "pat2", train_set, val_set, nproc=2)
    assert two is not None and two.epoch == 2 and len(_lines(tmp_path / "pat2", "stop")) == 1
    # patience is off without selection
    train(_tiny("optim.lr=0", "train.epochs=3", "train.patience=1", "train.best_metric=MissRate_5",
                "data.val_split=val", "gpu.channels_last=off"), tmp_path / "nopat", train_set, val_set)
    assert len(_lines(tmp_path / "nopat", "val")) == 3 and not _lines(tmp_path / "nopat", "stop")


def test_validation_logs_the_fusion_diagnostics(tmp_path: Path) -> None:
    train_set, val_set = TensorSet(16, 2, 0), TensorSet(8, 2, 1)
    train(_tiny("train.epochs=1", "gpu.channels_last=off"), tmp_path / "run", train_set, val_set)
    val = _lines(tmp_path / "run", "val")[0]
    for key in ("spread", "roughness", "branch0_minADE_5", "branch1_MissRate_5", "union_minADE_5",
                "union_oracle_minADE", "branch1_roughness", "target_roughness"):
        assert math.isfinite(val[key]), key
    assert val["union_oracle_minADE"] <= min(val["union_minADE_5"], val["branch0_minADE_5"])


def test_channels_last_auto_is_a_rule_and_the_benchmark_measures_on_a_copy() -> None:
    gpu = GpuConfig()
    assert resolve_channels_last(gpu) == "on" and gpu.channels_last == "on"  # recorded, never timed
    assert resolve_channels_last(GpuConfig(channels_last="off")) == "off"
    torch.manual_seed(0)
    model = ParallelNet(ModelConfig(branch_layers=["drivable", "agents"], num_modes=3, num_branch_modes=2,
                                    image_size=32, width_mult=0.25, hidden=16, fusion_dim=16))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    assert channels_last_speedup(model, torch.device("cpu"), 32, repeats=1) > 0
    assert torch.equal(torch.get_rng_state(), rng)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k  # BatchNorm statistics untouched too


def test_study_jobs_share_runs_order_seeds_and_resume(tmp_path: Path) -> None:
    from launch.experiments.study import aggregate, job_commands, study_jobs

    jobs = study_jobs("study", tmp_path / "runs", tmp_path / "results")
    seeds = [j.seed for j in jobs if j.seed is not None]
    assert seeds == sorted(seeds), "every row's seed 0 runs before any seed 1"
    by_table = {t: [j for j in jobs if j.table == t] for t in ("baselines", "layers", "loss")}
    assert {j.seed for j in by_table["baselines"] if j.seed is not None} == {0, 1, 2}
    assert {j.seed for j in by_table["layers"]} == {0, 1}
    assert sum(j.seed is None for j in jobs) == 2  # the two physics baselines, once each
    chosen = next(j for j in by_table["baselines"] if j.row.name == "parallelnet" and j.seed == 0)
    full = next(j for j in by_table["layers"] if j.row.name == "layers-1234" and j.seed == 0)
    assert full.run_dir == chosen.run_dir and full.result != chosen.result  # one run, two result files
    pma = next(j for j in by_table["baselines"] if j.row.name == "parallelnet-pma")
    assert "model.fusion_decoder=pma" in pma.row.overrides
    # the chosen readout: the chosen row's own run, evaluated with --set into its own folder
    cov = next(j for j in by_table["baselines"] if j.row.name == "parallelnet-coverage" and j.seed == 0)
    assert cov.run_dir == chosen.run_dir and cov.result != chosen.result
    ev = job_commands(cov, "val", "W", "v1.0-trainval", [])[-1]
    assert ev[:2] == ["parallelnet", "evaluate"] and "model.fusion_readout=coverage" in ev
    mtp = next(j for j in by_table["baselines"] if j.row.name == "mtp" and j.seed == 0)
    for name, run in (("parallelnet-minade", chosen.run_dir), ("mtp-minade", mtp.run_dir)):
        j = next(j for j in by_table["baselines"] if j.row.name == name and j.seed == 0)
        assert j.run_dir == run and "model.fusion_readout=minade" in job_commands(j, "val", "W", "v", [])[-1]
    soft = next(j for j in by_table["baselines"] if j.row.name == "parallelnet-soft" and j.seed == 0)
    soft_minade = next(j for j in by_table["baselines"] if j.row.name == "parallelnet-soft-minade"
                       and j.seed == 0)
    assert soft.run_dir != chosen.run_dir and soft_minade.run_dir == soft.run_dir  # its own run, 2 readouts
    assert "loss.fused_target=soft" in job_commands(soft, "val", "W", "v", [])[0]
    # the loss table's rows are four models: K_b follows K (sparse 3-mode and dense 12-mode models, as
    # the paper's), none of them the main row's run, and none sharing a run with another
    from launch.config import load_config

    loss = [j for j in by_table["loss"] if j.seed == 0]
    assert len({j.run_dir for j in loss}) == 4 and chosen.run_dir not in {j.run_dir for j in loss}
    for j in loss:
        model = load_config(j.row.config, j.row.overrides).model
        assert model.num_branch_modes == model.num_modes == int(j.row.name.rsplit("-", 1)[1])
    from launch.runs import find_summary

    plain = chosen.run_dir / "eval" / "val"
    plain.mkdir(parents=True)
    (plain / "summary.json").write_text("{}")
    assert find_summary(cov.run_dir, "val", cov.row.readout) is None  # the plain evaluation is not it
    assert find_summary(chosen.run_dir, "val") == plain / "summary.json"
    (plain / "summary.json").unlink()
    plain.rmdir()
    (chosen.run_dir / "eval").rmdir()
    chosen.run_dir.rmdir()
    # a run with a last.pt but no finished epoch list resumes; an untouched one starts
    cmds = job_commands(chosen, "val", "W", "v1.0-trainval", [])
    assert cmds[0][:2] == ["parallelnet", "train"] and "--resume" not in cmds[0] and "--seed" in cmds[0]
    chosen.run_dir.mkdir(parents=True)
    (chosen.run_dir / "last.pt").write_bytes(b"")
    assert job_commands(chosen, "val", "W", "v1.0-trainval", [])[0][-1] == "--resume"
    recs = [{"seed": s, "metrics": {"MinADEK_5": v, "OffRoadRate": 0.1}, "train_wall_s": 60.0 * s,
             "selected_on": "train_val"} for s, v in ((1, 2.0), (2, 3.0))]
    agg = aggregate(recs)
    assert agg["MinADEK_5"] == {"mean": 2.5, "min": 2.0, "max": 3.0, "std": 0.5} and agg["n"] == 2
    assert agg["train_min"] == pytest.approx(1.5) and agg["selected_on"] == ["train_val"]


def test_evaluate_records_the_selection_and_compare_refuses_a_leak(tiny_run: Path, copy_run) -> None:  # noqa: ANN001
    """The session's tiny run chose best.pt on mini_val (``train.selection=best``), the split it is scored
    on: evaluate records it, compare refuses the row unless told it may."""
    from launch.cli import main

    run = copy_run(tiny_run)  # evaluate writes RUN/eval
    assert main(["evaluate", "--run", str(run), "--split", "mini_val", "--batch-size", "32",
                 "--no-timing"]) == 0
    summary = json.loads((run / "eval" / "mini_val" / "summary.json").read_text())
    assert summary["selected_on"] == "mini_val" and summary["train_wall_s"] > 0
    out = run.parent / "tables"
    assert main(["compare", str(run), "--split", "mini_val", "--out", str(out)]) == 2
    assert not (out / "compare.md").exists()
    assert main(["compare", str(run), "--split", "mini_val", "--out", str(out),
                 "--allow-selection-on-reported-split"]) == 0


def test_study_tables_option_runs_only_the_named_tables(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from launch.cli import main

    base = ["compare", "--plan", "study", "--root", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res")]
    assert main([*base, "--tables", "baselines"]) == 0
    out = capsys.readouterr().out
    assert "parallelnet-pma-s2" in out and "mtp-s0" in out
    assert "layers-" not in out and "loss-" not in out
    assert not (tmp_path / "res").exists()  # a listing writes nothing
    assert main([*base, "--tables", "baselines,nope"]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "res").exists()


def test_study_rows_option_runs_only_the_named_rows(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from launch.cli import main

    base = ["compare", "--plan", "study", "--root", str(tmp_path / "runs"),
            "--results", str(tmp_path / "res"), "--tables", "baselines"]
    assert main([*base, "--rows", "parallelnet,mtp"]) == 0
    out = capsys.readouterr().out
    assert "parallelnet-s2" in out and "mtp-s1" in out
    assert "parallelnet-pma" not in out and "covernet" not in out and "physics_oracle" not in out
    assert main([*base, "--rows", "mtp,nope"]) == 2
    err = capsys.readouterr().err
    assert "nope" in err and "covernet" in err  # names the bad row and the choices
    assert not (tmp_path / "res").exists()


def test_study_copies_a_shared_runs_result_instead_of_training_it_again(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """`layers-1234-sS` is `parallelnet-sS`'s run: on a machine without the run folder, its recorded
    result is copied (no training: there is no dataroot here, so a training would fail the command)."""
    from launch.cli import main

    res = tmp_path / "res"
    (res / "baselines").mkdir(parents=True)
    metrics = {"MinADEK_5": 2.25, "MissRateTopK_2_5": 0.5}
    for s in (0, 1):
        (res / "baselines" / f"parallelnet-s{s}.json").write_text(json.dumps(
            {"table": "baselines", "row": "parallelnet", "seed": s, "split": "val", "metrics": metrics,
             "selected_on": "train_val", "train_wall_s": 600.0}))
    base = ["compare", "--plan", "study", "--root", str(tmp_path / "runs"), "--results", str(res),
            "--tables", "layers", "--rows", "layers-1234,layers-123"]
    assert main(base) == 0
    out = capsys.readouterr().out
    assert "layers-1234-s0.json: the same run and evaluation as baselines/parallelnet-s0.json" in out
    assert "will be copied" in out and "parallelnet train" in out  # layers-123 still has to train
    assert not (res / "layers").exists()  # a listing writes nothing
    assert main([*base[:-1], "layers-1234", "--execute"]) == 0
    for s in (0, 1):
        rec = json.loads((res / "layers" / f"layers-1234-s{s}.json").read_text())
        assert rec["table"] == "layers" and rec["row"] == "layers-1234" and rec["seed"] == s
        assert rec["copied_from"] == f"parallelnet-s{s}.json" and rec["metrics"] == metrics
        assert rec["row_overrides"] == rec["overrides"] and "model.branch_layers" in rec["row_overrides"][0]
    table = json.loads((res / "layers.json").read_text())["rows"]
    full = next(r for r in table if r["row"] == "layers-1234")
    assert full["n"] == 2 and full["MinADEK_5"]["mean"] == pytest.approx(2.25)
    # a source chosen on the reported split is refused like a trained row: exit 2, nothing recorded
    (res / "layers" / "layers-1234-s1.json").unlink()
    (res / "baselines" / "parallelnet-s1.json").write_text(json.dumps(
        {"split": "val", "metrics": metrics, "selected_on": "val"}))
    assert main([*base[:-1], "layers-1234", "--execute"]) == 2
    assert "selected on 'val'" in capsys.readouterr().err
    assert not (res / "layers" / "layers-1234-s1.json").exists()
    # a result scored on another split is no source: the job would train and evaluate instead
    (res / "baselines" / "parallelnet-s0.json").write_text(json.dumps({"split": "train_val", "metrics": {}}))
    (res / "layers" / "layers-1234-s0.json").unlink()
    assert main(base[:-2] + ["--rows", "layers-1234"]) == 0
    assert "parallelnet train" in capsys.readouterr().out


def test_a_study_row_takes_only_its_own_seed_files(tmp_path: Path) -> None:
    """`parallelnet-s*.json` would also match `parallelnet-soft-s0.json`: each row aggregates exactly
    `<row>-s<seed>.json` (the soft-target row once leaked into the main row's mean this way)."""
    from launch.experiments.study import study_plans, study_table

    res = tmp_path / "res"
    (res / "baselines").mkdir(parents=True)
    for name, value in (("parallelnet-s0", 2.0), ("parallelnet-s1", 3.0), ("parallelnet-soft-s0", 9.0),
                        ("parallelnet-soft-minade-s0", 7.0)):
        (res / "baselines" / f"{name}.json").write_text(json.dumps(
            {"seed": 0, "metrics": {"MinADEK_5": value}, "selected_on": "train_val"}))
    plan = next(p for p, _ in study_plans("study") if p.name == "baselines")
    rows = {r["row"]: r for r in study_table(plan, res)[0]}
    assert rows["parallelnet"]["n"] == 2 and rows["parallelnet"]["MinADEK_5"]["mean"] == pytest.approx(2.5)
    assert rows["parallelnet-soft"]["n"] == 1 and rows["parallelnet-soft"]["MinADEK_5"]["mean"] == 9.0
    assert rows["parallelnet-soft-minade"]["MinADEK_5"]["mean"] == 7.0 and rows["mtp"]["n"] == 0


def test_study_stops_on_a_result_or_run_made_under_an_older_row_definition(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A row whose definition changed (the loss rows once left K_b at the preset's 5) must not count a
    result file or a finished run folder made under the old one as its own: exit 2, the file or folder
    named with what differs, nothing run or written."""
    from launch.cli import main
    from launch.config import load_config, save_config

    res, runs = tmp_path / "res", tmp_path / "runs"
    old = ["model.num_modes=12", "loss.angle_scaling=described"]
    (res / "loss").mkdir(parents=True)
    stale = res / "loss" / "loss-angle-12-s0.json"
    stale.write_text(json.dumps({"table": "loss", "row": "loss-angle-12", "seed": 0, "row_overrides": old,
                                 "row_readout": [], "split": "val", "metrics": {"MinADEK_5": 2.0},
                                 "selected_on": "train_val"}))
    base = ["compare", "--plan", "study", "--root", str(runs), "--results", str(res), "--tables", "loss"]
    assert main(base) == 2
    err = capsys.readouterr().err
    assert "loss-angle-12-s0.json" in err and "model.num_branch_modes=12" in err and "aside" in err
    assert not (res / "loss.md").exists()  # no table was written from the stale file
    stale.unlink()
    run = runs / "loss-angle-12-s0"  # a run folder trained before the row changed
    run.mkdir(parents=True)
    save_config(load_config("study", old), run / "config.toml")
    assert main([*base, "--execute"]) == 2  # refused before any training (no dataroot here)
    err = capsys.readouterr().err
    assert str(run) in err and "model.num_branch_modes 5 -> 12" in err
    assert not (res / "loss" / "loss-angle-12-s0.json").exists()
    save_config(load_config("study", [*old, "model.num_branch_modes=12", "data.dataroot=elsewhere"]),
                run / "config.toml")  # the row's settings; what the command line sets may differ
    assert main(base) == 0
    assert "--out " + str(run) in capsys.readouterr().out


def test_the_branch_table_shares_the_reference_runs_and_gives_history_its_own_cache(tmp_path: Path) -> None:
    from launch.experiments.study import rasterize_command, row_cache, study_jobs

    jobs = study_jobs("study", tmp_path / "runs", tmp_path / "results")
    branch = [j for j in jobs if j.table == "branch"]
    assert sorted({j.row.name for j in branch}) == [
        "mtp", "mtp-history", "mtp-state-history", "mtp-width", "parallelnet", "parallelnet-history",
        "parallelnet-history-branch", "parallelnet-width"]
    seeds = {name: {j.seed for j in branch if j.row.name == name} for name in {j.row.name for j in branch}}
    assert seeds.pop("parallelnet-history-branch") == seeds.pop("mtp-state-history") == {0, 1, 2}
    assert set(map(frozenset, seeds.values())) == {frozenset({0, 1})}  # the rows' own seeds, else the table's
    hb = next(j for j in branch if j.row.name == "parallelnet-history-branch").row
    assert hb.overrides == [  # the study config's layers plus the history branch
        'model.branch_layers=["drivable+lane","lane+agents","drivable","agents","history"]']
    from launch.experiments.study import study_plans, study_table

    _, md = study_table(next(p for p, _ in study_plans("study") if p.name == "branch"), tmp_path / "results")
    assert "| ParallelNet (history branch) | not run |" in md  # no result file yet
    by = {(j.table, j.row.name, j.seed): j.run_dir for j in jobs}
    assert by[("branch", "parallelnet", 0)] == by[("baselines", "parallelnet", 0)]  # one run, two tables
    history = next(j for j in branch if j.row.name == "parallelnet-history")
    args, cache = row_cache(history.row, ["--nproc=2", "--set=data.cache=runs/study/cache"])
    assert cache == "runs/study/cache+raster.seconds_of_history=1"
    assert args == ["--nproc=2", f"--set=data.cache={cache}"]
    assert row_cache(next(j for j in branch if j.row.name == "mtp-width").row, ["--set", "data.cache=c"]) == (
        ["--set", "data.cache=c"], None)  # no raster change: the study's cache
    argv = rasterize_command(history.row, cache, "worlds/small", "v1.0-trainval")
    assert argv[:2] == ["parallelnet", "rasterize"] and "raster.seconds_of_history=1" in argv
    assert [argv[i + 1] for i, a in enumerate(argv) if a == "--split"] == ["train", "train_val", "val"]


def test_study_costs_span_the_seeds_and_count_a_covernet_row_with_its_seeds_lattice(tmp_path: Path) -> None:
    """CoverNet's lattice (so its candidates and parameters) differs by seed: a row's cost cells give the
    range over its seeds, and a row whose results recorded no cost is counted from its config with the
    lattice size another CoverNet result recorded for the same seed (not the other seed's, not the first
    file a glob lists): the uncosted row has seed 1 only, so seed 0's lattice would show."""
    from launch.experiments.study import study_plans, study_table

    res = tmp_path / "res"
    (res / "baselines").mkdir(parents=True)
    for seed, size in ((0, 347), (1, 336)):
        cost = {"parameters": 650000 + size, "train_flops_per_sample": 8.6e7, "candidates": size,
                "lattice_size": size}
        results = [(f"covernet-c20-s{seed}", {"cost": cost})] + ([(f"covernet-s{seed}", {})] if seed else [])
        for name, extra in results:
            (res / "baselines" / f"{name}.json").write_text(json.dumps(
                {"seed": seed, "metrics": {"MinADEK_5": 3.0}, "selected_on": "train_val", **extra}))
    plan = next(p for p, _ in study_plans("study") if p.name == "baselines")
    rows, md = study_table(plan, res)
    by_name = {r["row"]: r for r in rows}
    assert by_name["covernet-c20"]["cost"]["candidates"] == [336, 347]
    assert by_name["covernet"]["cost"]["candidates"] == [336, 336]  # counted with seed 1's lattice
    lines = {ln.split(" | ")[0]: ln for ln in md.splitlines() if ln.startswith("| CoverNet")}
    assert "| 336 |" in lines["| CoverNet"] and "| 336-347 |" in lines["| CoverNet (20 candidates)"]
    assert by_name["mtp"]["cost"] is None
