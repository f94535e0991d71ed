"""Evaluation: the challenge submission (global frame, validated), devkit scoring, physics baselines,
comparison tables, a trained run end to end, and the bad-input paths."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from nuscenes.prediction.helper import convert_global_coords_to_local

from data import atomic, physics_baselines, submission
from data.submission import SubmissionError
from launch import runs
from launch.evaluation import EvaluationError, evaluate
from launch.evaluation.tables import scalar_metrics
from launch.experiments import plans
from launch.runs import RunFolderError

VERSION = "v1.0-mini"
SPLIT = "mini_val"

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def helper(mini_world):
    from data.nuscenes_io import open_nuscenes

    return open_nuscenes(mini_world, VERSION)[1]


@pytest.fixture(scope="module")
def tokens(mini_world):
    from data.nuscenes_io import split_tokens

    return split_tokens(SPLIT, mini_world)


@pytest.fixture(scope="module")
def baseline_runs(mini_world, tmp_path_factory):
    """Both physics baselines evaluated on the mini world's val split, as `parallelnet evaluate` does."""
    root = tmp_path_factory.mktemp("runs")
    results = {}
    for name in physics_baselines.BASELINES:
        results[name] = evaluate.evaluate_baseline(name, mini_world, VERSION, SPLIT,
                                                   out_dir=root / name / "eval" / SPLIT)
    return root, results


def _local(predictions, helper):
    """The same predictions moved back into each agent's frame (the classic submission mistake)."""
    out = []
    for p in predictions:
        ann = helper.get_sample_annotation(p["instance"], p["sample"])
        modes = [convert_global_coords_to_local(np.asarray(m), ann["translation"], ann["rotation"])
                 for m in p["prediction"]]
        out.append({**p, "prediction": np.stack(modes).tolist()})
    return out


# --------------------------------------------------------------------------------------------------
# Submission construction (no world needed)
# --------------------------------------------------------------------------------------------------


def test_to_global_inverts_the_devkits_global_to_local():
    rng = np.random.default_rng(0)
    b, k = 6, 3
    local = rng.normal(scale=8.0, size=(b, k, 12, 2))
    yaws = rng.uniform(-np.pi, np.pi, size=b)
    rot = np.stack([np.cos(yaws / 2), np.zeros(b), np.zeros(b), np.sin(yaws / 2)], 1)  # (w, x, y, z)
    trans = rng.uniform(300, 1500, size=(b, 2))
    probs = rng.dirichlet(np.ones(k), size=b)
    preds = submission.to_global_predictions(local, probs, [f"i{j}" for j in range(b)],
                                           [f"s{j}" for j in range(b)], trans, rot)
    assert len(preds) == b
    for j, p in enumerate(preds):
        glob = np.asarray(p["prediction"])
        assert glob.shape == (k, 12, 2)
        assert np.linalg.norm(glob - trans[j], axis=-1).max() > 1.0  # moved, not copied
        for m in range(k):
            back = convert_global_coords_to_local(glob[m], (*trans[j], 0.0), tuple(rot[j]))
            np.testing.assert_allclose(back, local[j, m], atol=1e-9)
        np.testing.assert_allclose(p["probabilities"], probs[j])


def test_to_global_refuses_shapes_the_challenge_rejects():
    args = (["i"], ["s"], np.zeros((1, 2)), np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(SubmissionError, match="at most 25 modes"):
        submission.to_global_predictions(np.zeros((1, 26, 12, 2)), np.ones((1, 26)) / 26, *args)
    with pytest.raises(SubmissionError, match="12 future steps"):
        submission.to_global_predictions(np.zeros((1, 3, 6, 2)), np.ones((1, 3)) / 3, *args)
    with pytest.raises(SubmissionError, match="probabilities"):
        submission.to_global_predictions(np.zeros((1, 3, 12, 2)), np.ones((1, 4)) / 4, *args)


def test_atomic_write_leaves_no_partial_file(tmp_path):
    target = tmp_path / "x.json"
    atomic.atomic_write_json(target, {"a": 1})
    with pytest.raises(TypeError):
        atomic.atomic_write_json(target, {"a": object()})  # not serializable: fails mid-write
    assert json.loads(target.read_text()) == {"a": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    plain = tmp_path / "plain"
    plain.write_text("")
    assert target.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777  # the umask's mode, not 0600


# --------------------------------------------------------------------------------------------------
# Physics baselines and scoring on the mini world
# --------------------------------------------------------------------------------------------------


def test_baseline_evaluation_writes_a_valid_scored_submission(baseline_runs, helper, tokens):
    _, results = baseline_runs
    for name, res in results.items():
        files = sorted(p.name for p in res.out_dir.iterdir())
        assert files == ["metrics.json", "submission.json", "summary.json"]
        sub = json.loads((res.out_dir / "submission.json").read_text())
        assert len(sub) == len(tokens)
        submission.validate_submission(sub, helper, expected_tokens=tokens)
        metrics = json.loads((res.out_dir / "metrics.json").read_text())
        for key in ("MinADEK_1", "MinADEK_5", "MinADEK_10", "MinFDEK_1", "MissRateTopK_2_5",
                    "MissRateTopK_2_10", "OffRoadRate"):
            assert key in metrics, (name, key)
        values = scalar_metrics(metrics)
        assert all(np.isfinite(v) for v in values.values())
        # one mode: every k gives the same number
        assert values["MinADEK_1"] == values["MinADEK_5"] == values["MinADEK_10"]
        assert 0.0 <= values["OffRoadRate"] <= 1.0
    cv = scalar_metrics(results["constant_velocity"].metrics)
    po = scalar_metrics(results["physics_oracle"].metrics)
    # the oracle picks the best of four models including constant velocity, per agent, by L2 (~ADE)
    assert po["MinADEK_1"] <= cv["MinADEK_1"] + 1e-9


def test_scores_equal_the_devkit_metric_classes(baseline_runs, helper):
    """metrics.json equals the devkit's own metric classes applied to submission.json (OffRoadRate aside,
    whose lean variant data.devkit_eval tests against the devkit's class)."""
    from nuscenes.eval.prediction.compute_metrics import compute_metrics
    from nuscenes.eval.prediction.config import PredictionConfig
    from nuscenes.eval.prediction.metrics import MinADEK, MinFDEK, MissRateTopK, RowMean, flatten_metrics

    _, results = baseline_runs
    res = results["constant_velocity"]
    sub = json.loads((res.out_dir / "submission.json").read_text())
    ks = [1, 5, 10]
    metrics = [MinFDEK(ks, [RowMean()]), MinADEK(ks, [RowMean()]), MissRateTopK(ks, [RowMean()], tolerance=2)]
    devkit = flatten_metrics(compute_metrics(sub, helper, PredictionConfig(metrics, seconds=6)), metrics)
    ours = json.loads((res.out_dir / "metrics.json").read_text())
    for key, value in devkit.items():
        assert ours[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


@pytest.mark.timeout(240)
def test_the_devkit_command_line_scores_the_file_the_same(baseline_runs, mini_world, tmp_path):
    """The challenge's own CLI (with the devkit's full-size OffRoadRate) reproduces metrics.json."""
    _, results = baseline_runs
    res = results["physics_oracle"]
    sub = tmp_path / "submission.json"
    sub.write_text((res.out_dir / "submission.json").read_text())
    subprocess.run([sys.executable, "-m", "nuscenes.eval.prediction.compute_metrics", "--version", VERSION,
                    "--data_root", str(mini_world), "--submission_path", str(sub)], check=True,
                   capture_output=True, timeout=230)
    nested = json.loads((tmp_path / "submission_metrics.json").read_text())
    ours = scalar_metrics(json.loads((res.out_dir / "metrics.json").read_text()))
    for name, aggs in nested.items():
        values = aggs["RowMean"]
        if name == "OffRoadRate":
            assert ours["OffRoadRate"] == pytest.approx(values[0], abs=1e-12)
            continue
        for k, v in zip((1, 5, 10), values, strict=True):
            assert ours[f"{name}_{k}"] == pytest.approx(v, abs=1e-12), (name, k)


# --------------------------------------------------------------------------------------------------
# Bad input
# --------------------------------------------------------------------------------------------------


def test_local_coordinates_are_refused(baseline_runs, helper, tokens):
    _, results = baseline_runs
    sub = json.loads((results["constant_velocity"].out_dir / "submission.json").read_text())
    submission.validate_submission(sub, helper, expected_tokens=tokens)
    with pytest.raises(SubmissionError, match="convert_local_coords_to_global") as err:
        submission.validate_submission(_local(sub, helper), helper, expected_tokens=tokens)
    assert "ground-truth extent" in str(err.value)


def test_wrong_shapes_and_coverage_are_refused(baseline_runs, helper, tokens):
    _, results = baseline_runs
    sub = json.loads((results["constant_velocity"].out_dir / "submission.json").read_text())
    short = [dict(p) for p in sub]
    short[0] = {**short[0], "prediction": np.asarray(short[0]["prediction"])[:, :6].tolist()}
    with pytest.raises(SubmissionError, match=r"\[12, 2\]"):
        submission.validate_submission(short, helper)
    many = [dict(p) for p in sub]
    many[1] = {**many[1], "prediction": np.repeat(np.asarray(many[1]["prediction"]), 26, 0).tolist(),
               "probabilities": (np.ones(26) / 26).tolist()}
    with pytest.raises(SubmissionError, match="more than 25 modes"):
        submission.validate_submission(many, helper)
    flat = [dict(p) for p in sub]
    flat[2] = {**flat[2], "prediction": np.asarray(flat[2]["prediction"])[0].tolist()}
    with pytest.raises(SubmissionError, match="three dimensions"):
        submission.validate_submission(flat, helper)
    with pytest.raises(SubmissionError, match="missing"):
        submission.validate_submission(sub[1:], helper, expected_tokens=tokens)
    with pytest.raises(SubmissionError, match="predicted twice"):
        submission.validate_submission(sub + sub[:1], helper)
    with pytest.raises(SubmissionError, match="not an annotation"):
        submission.validate_submission([{**sub[0], "instance": "f" * 32}], helper)
    nan = [dict(p) for p in sub]
    bad = np.asarray(nan[0]["prediction"])
    bad[0, 3, 0] = np.nan
    nan[0] = {**nan[0], "prediction": bad.tolist()}
    with pytest.raises(SubmissionError, match="non-finite"):
        submission.validate_submission(nan, helper)


def test_a_split_the_dataroot_does_not_have(mini_world, tmp_path):
    with pytest.raises(EvaluationError, match="no_such_split"):
        evaluate.evaluate_baseline("constant_velocity", mini_world, VERSION, "no_such_split",
                                   out_dir=tmp_path / "a")
    # a dataroot whose challenge file lists no mini_val scene (the same tables and maps, linked)
    root = tmp_path / "root"
    (root / "maps" / "prediction").mkdir(parents=True)
    (root / VERSION).symlink_to(mini_world / VERSION)
    for sub in (mini_world / "maps").iterdir():
        if sub.name != "prediction":
            (root / "maps" / sub.name).symlink_to(sub)
    scenes = json.loads((mini_world / "maps" / "prediction" / "prediction_scenes.json").read_text())
    from nuscenes.utils.splits import create_splits_scenes

    val_names = set(create_splits_scenes()["mini_val"])
    kept = {k: v for k, v in scenes.items() if k not in val_names}
    assert kept and len(kept) < len(scenes)
    (root / "maps" / "prediction" / "prediction_scenes.json").write_text(json.dumps(kept))
    with pytest.raises(EvaluationError, match="mini_val"):
        evaluate.evaluate_baseline("constant_velocity", root, VERSION, SPLIT, out_dir=tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    with pytest.raises(EvaluationError, match="version folder"):
        evaluate.evaluate_baseline("constant_velocity", root, "v1.0-trainval", "val", out_dir=tmp_path / "c")


def test_a_run_folder_without_checkpoint(tmp_path, capsys):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.toml").write_text("[model]\narch = 'parallelnet'\n")
    with pytest.raises(RunFolderError, match="no checkpoint best.pt"):
        runs.check_evaluable(run_dir)
    (run_dir / "last.pt").write_bytes(b"")
    with pytest.raises(RunFolderError, match="--checkpoint last"):
        runs.check_evaluable(run_dir)
    with pytest.raises(RunFolderError, match="does not exist"):
        runs.check_evaluable(tmp_path / "nowhere")
    from launch.cli import main

    assert main(["evaluate", "--run", str(tmp_path / "nowhere")]) == 2
    assert "does not exist; train one with" in capsys.readouterr().err
    assert not (tmp_path / "nowhere").exists()


# --------------------------------------------------------------------------------------------------
# Comparison tables
# --------------------------------------------------------------------------------------------------


def test_compare_writes_paper_layout_tables_with_provenance(baseline_runs, tmp_path, capsys):
    root, results = baseline_runs
    from launch.cli import main

    rc = main(["compare", str(root / "physics_oracle"), str(root / "constant_velocity"), "--split", SPLIT,
               "--out", str(tmp_path), "--name", "t"])
    assert rc == 0
    md = (tmp_path / "t.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| Method"))
    assert [c.strip() for c in header.strip("|").split("|")][1:7] == [
        "minADE5", "minADE10", "MissRateTop5", "MissRateTop10", "minFDE1", "offRoadRate"]
    table = json.loads((tmp_path / "t.json").read_text())
    rows = {r["label"]: r for r in table["rows"]}
    assert set(rows) == {"Physics oracle", "Constant velocity"}
    po = scalar_metrics(results["physics_oracle"].metrics)
    assert rows["Physics oracle"]["metrics"]["MinADEK_5"] == pytest.approx(po["MinADEK_5"])
    assert f"{po['MinADEK_5']:.3f}" in md
    for r in rows.values():
        assert any("parallelnet evaluate --baseline" in c for c in r["commands"])
        assert r["run"] and r["split"] == SPLIT
    # the better of the two on minADE5 is bold
    cv = scalar_metrics(results["constant_velocity"].metrics)
    best = min(po["MinADEK_5"], cv["MinADEK_5"])
    assert f"**{best:.3f}**" in md


def test_plans_list_what_reproduces_each_row(tmp_path, baseline_runs):
    plan = plans.builtin_plan("layers", "quick")
    assert [r.label for r in plan.rows] == ["2, 3, 4", "1, 2, 4", "1, 2, 3", "1, 2, 3, 4"]
    assert plan.rows[0].overrides == ['model.branch_layers=["lane+agents","drivable","agents"]']
    from launch.config import load_config

    for r in plan.rows + plans.builtin_plan("loss", "quick").rows + plans.builtin_plan("baselines",
                                                                                           "quick").rows:
        if r.baseline is None:  # every override is a valid config
            load_config(r.config, r.overrides)
    rows, todo = plans.plan_rows(plan, tmp_path, "val", "worlds/small", "v1.0-trainval")
    assert all(r.metrics is None and r.note == "not run yet" for r in rows)
    assert len(todo) == 2 * len(plan.rows)  # train + evaluate each
    assert todo[0][:4] == ["parallelnet", "train", "--config", "quick"]
    assert "--set" in todo[0] and any("branch_layers" in a for a in todo[0])
    # --nproc reaches the ParallelNet rows only: the single-image baselines train in one process
    base_rows, base_todo = plans.plan_rows(plans.builtin_plan("baselines", "quick"), tmp_path, "val",
                                             "worlds/small", "v1.0-trainval", ["--nproc=2", "--seed", "3"])
    trains = {r.label: r.commands[0] for r in base_rows if r.commands[0].startswith("parallelnet train")}
    assert set(trains) == {"MTP", "CoverNet", "ParallelNet"}
    assert "--nproc=2" in trains["ParallelNet"] and "--seed 3" in trains["ParallelNet"]
    assert "--nproc" not in trains["MTP"] and "--seed 3" in trains["MTP"]
    assert "--nproc" not in trains["CoverNet"]
    # the shipped plan parses and its configs load
    seeds = plans.load_plan(str(Path(__file__).resolve().parents[1] / "launch" / "plans" / "seeds.toml"))
    assert [r.name for r in seeds.rows] == ["layers-1234", "seed-1", "seed-2", "mtp-seed-1"]
    for r in seeds.rows:
        load_config(r.config, r.overrides)
    plan_file = tmp_path / "mine.toml"
    plan_file.write_text('title = "mine"\n[[row]]\nlabel = "CV"\nname = "constant_velocity"\n'
                         'baseline = "constant_velocity"\n[[row]]\nlabel = "six modes"\nconfig = "quick"\n'
                         'set = ["model.num_modes=6"]\n')
    mine = plans.load_plan(str(plan_file))
    rows, todo = plans.plan_rows(mine, baseline_runs[0], SPLIT, "D", VERSION)
    assert rows[0].metrics is not None and rows[0].metrics["MinADEK_5"] == pytest.approx(
        scalar_metrics(baseline_runs[1]["constant_velocity"].metrics)["MinADEK_5"])
    assert rows[1].metrics is None and rows[1].config == "quick --set model.num_modes=6"
    assert [a[:2] for a in todo] == [["parallelnet", "train"], ["parallelnet", "evaluate"]]
    bad = tmp_path / "bad.toml"
    bad.write_text('[[row]]\nlabel = "x"\nconfig = "quick"\nsets = []\n')
    with pytest.raises(ValueError, match="unknown keys"):
        plans.load_plan(str(bad))


# --------------------------------------------------------------------------------------------------
# A trained run, end to end
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained_run(tiny_run, tmp_path_factory):
    """A copy of the session's tiny run (tests/conftest.py: 4 steps on the mini world, the `top` readout,
    its cache holding the evaluated split): evaluations write into it."""
    import shutil

    run_dir = tmp_path_factory.mktemp("trained") / "run"
    shutil.copytree(tiny_run, run_dir)
    return run_dir


@pytest.mark.timeout(300)
def test_evaluate_a_trained_run(trained_run, mini_world, helper, tokens, capsys):
    from launch.cli import main

    run_dir = trained_run
    rc = main(["evaluate", "--run", str(run_dir), "--split", SPLIT, "--batch-size", "16"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "ms/scene at batch 100" in out
    ev = run_dir / "eval" / SPLIT
    sub = json.loads((ev / "submission.json").read_text())
    submission.validate_submission(sub, helper, expected_tokens=tokens)
    assert {len(p["prediction"]) for p in sub} == {3}
    summary = json.loads((ev / "summary.json").read_text())
    assert summary["kind"] == "run" and summary["num_predictions"] == len(tokens)
    assert summary["timing"]["batch_size"] == 100 and summary["timing"]["ms_per_scene"] > 0
    values = scalar_metrics(summary["metrics"])
    assert all(np.isfinite(v) for v in values.values())
    # the submission is the model's output mapped to global coordinates
    from launch.training.build import load_run_model

    model, cfg = load_run_model(run_dir, which="best")
    ds = evaluate.build_eval_dataset(cfg, mini_world, VERSION, SPLIT)
    item = ds[len(ds) // 2]
    with torch.inference_mode():
        traj, logits = model.eval()(item["images"][None], item["state"][None])
    entry = next(p for p in sub
                 if p["instance"] == item["instance_token"] and p["sample"] == item["sample_token"])
    ann = helper.get_sample_annotation(entry["instance"], entry["sample"])
    for m in range(3):
        back = convert_global_coords_to_local(np.asarray(entry["prediction"][m]), ann["translation"],
                                              ann["rotation"])
        np.testing.assert_allclose(back, traj[0, m].double().numpy(), atol=1e-3)
    probs = torch.softmax(logits[0].double(), -1).numpy()
    np.testing.assert_allclose(entry["probabilities"], probs, atol=1e-5)


@pytest.mark.timeout(300)
def test_branch_parallel_inference_and_a_readout_override_give_the_one_process_submission(trained_run,
                                                                                           tmp_path):
    """``evaluate --nproc 2 --set model.fusion_readout=...``: two real gloo ranks (two branches each, the
    fusion on rank 0) predict what one process predicts with the same override, which reaches the ranks
    (the readout differs from the run's `top`); the result goes to its own folder and records the readout;
    a layout that does not fit and a weight setting are refused, leaving nothing."""
    def subs(result):
        entries = json.loads((result.out_dir / "submission.json").read_text())
        return [(p["instance"], p["sample"]) for p in entries], np.array([p["prediction"] for p in entries])

    keys, top = subs(evaluate.evaluate_run(trained_run, SPLIT, batch_size=50, out_dir=tmp_path / "top",
                                           timing=False, progress=False))
    # at 0.3 m some of this four-step model's hypotheses (all within a metre or so) are skipped
    sets = ["model.fusion_readout=nms", "model.fusion_radius=0.3"]
    one = evaluate.evaluate_run(trained_run, SPLIT, batch_size=50, timing=False, progress=False,
                                overrides=sets)
    assert one.out_dir == trained_run / "eval" / f"{SPLIT}+fusion_readout=nms+fusion_radius=0.3"
    assert one.summary["readout"] == {"fusion_readout": "nms", "fusion_radius": 0.3}
    assert "--set model.fusion_readout=nms" in one.summary["command"]
    one_keys, a = subs(one)
    assert one_keys == keys and a.shape == top.shape and not np.allclose(a, top)
    two = evaluate.evaluate_run(trained_run, SPLIT, batch_size=50, nproc=2, out_dir=tmp_path / "two",
                                timing=False, overrides=sets)
    two_keys, b = subs(two)
    assert two_keys == keys
    np.testing.assert_allclose(b, a, atol=1e-4)  # the ranks read out the same way
    assert two.summary["timing_branch_parallel"]["ms_per_scene"] > 0
    assert "2 ranks" in two.summary["timing_branch_parallel"]["device"]
    with pytest.raises(EvaluationError, match="cannot place 4 branches on 6 ranks"):
        evaluate.evaluate_run(trained_run, SPLIT, nproc=6, out_dir=tmp_path / "six", timing=False)
    with pytest.raises(EvaluationError, match="only the readout settings"):
        evaluate.evaluate_run(trained_run, SPLIT, out_dir=tmp_path / "bad", timing=False,
                              overrides=["model.num_modes=5"])
    assert not (tmp_path / "six").exists() and not (tmp_path / "bad").exists()


def test_demo_stages_are_valid_commands(tmp_path):
    """Every stage of `parallelnet demo` parses with the real CLI (a renamed flag fails here first)."""
    from launch.cli import build_parser
    from launch.experiments import demo, demo_report

    plan = demo.DemoPlan(world=tmp_path / "w", version="v1.0-trainval", preset="small", runs=tmp_path / "r",
                         report=tmp_path / "rep", split="val", nproc=2,
                         train_args=["--max-steps", "5", "--set", "data.val_split=train_val"])
    parser = build_parser()
    stages = demo.build_stages(plan)
    assert [s.name for s in stages][:3] == ["world", "train ParallelNet", "train MTP"]
    for stage in stages:
        assert stage.argv[0] == "parallelnet"
        parser.parse_args(stage.argv[1:])
    train_pn = stages[1].argv
    assert train_pn[train_pn.index("--nproc") + 1] == "2" and "--max-steps" in train_pn
    report = demo_report.write_report(plan, stages, 1.0)
    text = report.read_text()
    assert "not nuScenes results" in text and "Demo goal" in text


def test_resumed_demo_keeps_stage_times_and_the_commands_that_made_the_runs(tmp_path, monkeypatch):
    """A stage done by an earlier demo keeps the seconds and the command line it ran with (ParallelNet's
    with its --nproc), and the report adds them up instead of saying the demo took this call's time."""
    from launch.experiments import demo, demo_report

    plan = demo.DemoPlan(world=tmp_path / "w", version="v1.0-trainval", preset="small", runs=tmp_path / "r",
                         report=tmp_path / "rep", split="val", nproc=2)
    real = demo.build_stages(plan)
    pn_train = next(s for s in real if s.name == "train ParallelNet")
    reproduce = "\n".join(demo_report._reproduce_lines(real))
    assert "--nproc 2" in reproduce.split("- MTP")[0] and "evaluate --run" in reproduce
    png = tmp_path / "fan.png"
    argv = ["parallelnet", "visualize", "fan-in", "--world-size", "2", "--out", str(png)]
    cheap = [demo.Stage("world", argv, png)]
    monkeypatch.setattr(demo, "build_stages", lambda p: [demo.Stage(s.name, list(s.argv), s.done_when)
                                                          for s in cheap])
    first, _, failed = demo.run_stages(plan)
    assert failed is None and first[0].status == "ok" and first[0].seconds > 0
    again, this_call_s, _ = demo.run_stages(plan)
    assert again[0].earlier and again[0].seconds == pytest.approx(first[0].seconds)
    assert again[0].argv == cheap[0].argv and this_call_s < first[0].seconds
    text = demo_report.write_report(plan, again, this_call_s).read_text()
    assert "in an earlier `parallelnet demo`" in text and "Total wall time" not in text
    assert pn_train.argv[pn_train.argv.index("--nproc") + 1] == "2"


def test_demo_prediction_shape_is_frame_free_and_sees_collapse(tmp_path):
    """The demo's spread/roughness come from the global-frame submission: a rigid motion of the frame
    changes neither, collapsed modes read 0 spread and a zig-zag reads rougher than a straight line."""
    from launch.experiments import demo_report

    rng = np.random.default_rng(0)
    t = np.arange(1, 13, dtype=np.float64)
    straight = np.stack([np.zeros(12), 2.0 * t], -1)  # [12, 2]
    fans = np.stack([straight + np.stack([k * 0.1 * t**1.5, np.zeros(12)], -1) for k in range(-2, 3)])
    zig = fans + np.stack([np.zeros(12), 0.8 * (-1.0) ** t], -1)[None]

    def write(run, modes):
        out = run / "eval" / "val"
        out.mkdir(parents=True)
        sub = [{"instance": f"i{i}", "sample": f"s{i}", "prediction": m.tolist(),
                "probabilities": rng.dirichlet(np.ones(5)).tolist()} for i, m in enumerate(modes)]
        (out / "submission.json").write_text(json.dumps(sub))

    c, s_ = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s_], [s_, c]])
    write(tmp_path / "a", [fans, fans])
    write(tmp_path / "b", [fans @ rot.T + [300.0, -40.0], fans @ rot.T + [12.0, 900.0]])
    write(tmp_path / "c", [np.repeat(straight[None], 5, 0)] * 2)
    write(tmp_path / "d", [zig, zig])
    a, b, c_, d = (demo_report.prediction_shape(tmp_path / x, "val") for x in "abcd")
    assert a["spread"] > 5 and a["spread"] == pytest.approx(b["spread"])
    assert a["roughness"] == pytest.approx(b["roughness"])
    assert c_["spread"] == 0 and c_["roughness"] == pytest.approx(0, abs=1e-9)
    assert d["roughness"] > 5 * a["roughness"]
    text = demo_report.versus_mtp(
        {"MinADEK_5": 2.0, "MissRateTopK_2_5": 0.6, "MinFDEK_1": 9.0, "OffRoadRate": 0.1},
        {"MinADEK_5": 2.5, "MissRateTopK_2_5": 0.8, "MinFDEK_1": 9.0, "OffRoadRate": 0.2},
        {"ParallelNet (quick)": a, "MTP (quick)": c_}, 550)
    assert "550 training steps" in text and "minADE5 2.000 vs 2.500 (0.80x)" in text
    assert "MissRateTop5 0.600 vs 0.800 (0.75x)" in text


def test_progress_off_a_terminal_is_plain_lines_with_step_rate_and_eta():
    """Off a terminal (a log, CI, a cluster job) training prints a plain line when one is due, validation
    inside it its own lines on the same console, and an exception leaves the error as the last line."""
    import io

    from rich.console import Console

    from launch import console

    buf = io.StringIO()
    log = Console(file=buf, width=60)  # a file: not a terminal, no live bar
    assert not log.is_terminal
    with console.StepProgress("train", console=log, per_step=32, every_s=0.0) as bar:
        bar.add_task("train", total=4, completed=0, info="")
        for step in range(1, 5):
            bar.update(bar.task, completed=step, info=f"loss {1.0 / step:.3f}")
        assert console.progress_active()
        with console.StepProgress("validate", 2, per_step=8, every_s=3600.0) as val:
            val.advance()
            val.advance()
    assert not console.progress_active()
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("train 1/4 (25%) | ") and "samples/s | loss 1.000 | elapsed" in lines[0]
    assert all(len(line) > 60 for line in lines[:1])  # one line each, never wrapped at the width
    assert [line.split(" |")[0] for line in lines] == [
        "train 1/4 (25%)", "train 2/4 (50%)", "train 3/4 (75%)", "train 4/4 (100%)", "validate 2/2 (100%)",
        "train 4/4 (100%)"]
    assert "ETA 0:00" in lines[3]
    buf.truncate(0)
    buf.seek(0)
    with pytest.raises(RuntimeError), console.StepProgress("evaluate", 3, console=log, every_s=3600.0) as bar:
        bar.advance()
        raise RuntimeError("boom")
    assert buf.getvalue() == ""


def test_compare_terminal_table_keeps_numbers_whole_and_run_folders_out_of_cells():
    """At 80 columns every number stays on one line, a long label wraps at its spaces over at most three
    lines, and the run folders (long paths) are printed under the table, one line each."""
    import io

    from rich.console import Console

    from launch.evaluation.tables import PAPER_COLUMNS, Row, run_lines, to_rich

    metrics = {key: 11.017 if "FDE" in key else 0.696 for _, key in PAPER_COLUMNS}
    run = "runs/study/parallelnet-select-fusion-minade-readout-seed-2-of-a-long-study"
    rows = [Row("ParallelNet (quick, select fusion, minade readout)", run, None, "parallelnet", metrics,
                "val", []),
            Row("MTP", "runs/mtp", None, "mtp", metrics, "val", [])]
    buf = io.StringIO()
    Console(file=buf, width=80).print(to_rich("Comparison", rows))
    text = buf.getvalue()
    assert text.count("11.017") == 2 and text.count("0.696") == 10
    assert run not in text and "runs/study" not in text
    lines = text.splitlines()
    first = next(i for i, line in enumerate(lines) if "ParallelNet" in line)
    mtp = next(i for i, line in enumerate(lines) if line.lstrip().startswith("MTP"))
    assert "0.696" in lines[first] and mtp - first <= 3  # the label's lines: at most three
    assert run_lines(rows)[0] == f"ParallelNet (quick, select fusion, minade readout): {run}"
