"""``parallelnet probe``: a run's fusion retrained alone on its frozen branches (the session's tiny run on
the mini world's cache, and an MTP run)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from launch.evaluation import probe
from tests.settings import CACHE_SPLIT, TINY_TRAINING

torch.set_num_threads(1)
FULL = "drivable+lane+ped_crossing+walkway+agents"


@pytest.fixture(scope="module")
def run(tiny_run) -> Path:
    """The session's tiny run (tests/conftest.py): a ParallelNet (select fusion, 4 branches x 2 hypotheses,
    K = 3, the `top` readout) trained 4 steps. The probe writes nothing into it."""
    return tiny_run


def _cfg(**kw) -> probe.ProbeConfig:
    return probe.ProbeConfig(**{"epochs": 0, "train_split": CACHE_SPLIT, "split": CACHE_SPLIT, **kw})


@pytest.mark.parametrize("readout", ["top", "minade"])
def test_epoch_zero_is_the_run_as_evaluated(run, readout):
    """Before any training the probe scores the run's own fusion: the numbers of the prediction path
    that evaluate and validation use, with the same readout."""
    from data.metrics import prediction_metrics
    from launch.training.build import build_dataset, load_run_model, local_engine
    from launch.training.predict import predict_dataset

    sets = [f"model.fusion_readout={readout}"]
    result = probe.probe_fusion(run, _cfg(), sets, progress=False)
    model, cfg = load_run_model(run, overrides=sets)
    ds = build_dataset(cfg, CACHE_SPLIT)
    out = predict_dataset(local_engine(cfg, model, torch.device("cpu")), ds, 8)
    target = np.stack([np.asarray(ds[i]["target"]) for i in range(len(ds))])
    want = prediction_metrics(out.trajectories, out.probabilities, target)
    got = result["seeds"][0]["epochs"][0]
    assert result["readout"]["fusion_readout"] == readout and result["split_samples"] == len(ds)
    for k in probe.METRICS:
        assert got[k] == pytest.approx(want[k], abs=1e-5), k
    assert got["train_loss"] is None and np.isfinite(got["probe_loss"])
    # the union oracle is a bound on every K-mode output of the same hypotheses
    assert result["union_oracle"] <= got["minADE_10"] + 1e-6


def test_fresh_select_fusion_starts_as_the_union_top_k(run):
    """``--init fresh`` rebuilds the fusion: a fresh select fusion scores each hypothesis by its branch's
    own log-probability, so epoch 0 is the union's top K (``fusion_diagnostics``' union_minADE_5 for K >= 5,
    here the top 3 of the 8 by branch probability)."""
    from data.metrics import prediction_metrics
    from launch.training.build import build_dataset, load_run_model

    result = probe.probe_fusion(run, _cfg(init="fresh"), progress=False)
    model, cfg = load_run_model(run)
    frozen = probe.frozen_outputs(model, build_dataset(cfg, CACHE_SPLIT), torch.device("cpu"))
    flat = frozen.traj.flatten(1, 2)  # [S, 8, 12, 2]
    logp = torch.log_softmax(frozen.logits, dim=-1).flatten(1)  # [S, 8]
    top = logp.topk(cfg.model.num_modes, dim=1).indices
    picked = flat.gather(1, top[:, :, None, None].expand(-1, -1, 12, 2))
    want = prediction_metrics(picked, logp.gather(1, top), frozen.target)
    got = result["seeds"][0]["epochs"][0]
    assert got["minADE_5"] == pytest.approx(want["minADE_5"], abs=1e-5)
    assert got["MissRate_5"] == pytest.approx(want["MissRate_5"], abs=1e-6)
    trained = probe.probe_fusion(run, _cfg(), progress=False)["seeds"][0]["epochs"][0]
    assert trained["probe_loss"] != pytest.approx(got["probe_loss"])  # the run's fusion is not a fresh one
    # a fresh fusion of another architecture: the refine decoder, wider, also starts as the union's top K
    sets = ["model.fusion_decoder=refine", "model.fusion_dim=32"]
    other = probe.probe_fusion(run, _cfg(init="fresh"), sets, progress=False)
    assert other["fusion"]["fusion_decoder"] == "refine" and other["fusion"]["fusion_dim"] == 32
    assert other["seeds"][0]["epochs"][0]["minADE_5"] == pytest.approx(want["minADE_5"], abs=1e-5)


def test_training_the_fusion_fits_its_training_set_and_is_seeded(run):
    """Only the fusion trains: on 16 frozen samples it overfits (the classification term falls, the
    regression term of the select fusion is fixed by the frozen hypotheses); the same seed gives the same
    records, another seed other ones."""
    kw = {"init": "fresh", "epochs": 6, "lr": 3e-3, "batch_size": 4, "max_train_samples": 16}
    sets = ["loss.fallback=closest"]  # the run's random best-mode pick would give no target to fit
    a = probe.probe_fusion(run, _cfg(**kw, seeds=[0, 1]), sets, progress=False)
    b = probe.probe_fusion(run, _cfg(**kw, seeds=[0]), sets, progress=False)
    assert a["loss"]["fallback"] == "closest"
    epochs = a["seeds"][0]["epochs"][1:]
    assert epochs[-1]["train_cls"] < 0.8 * epochs[0]["train_cls"]
    assert epochs[-1]["train_reg"] == pytest.approx(epochs[0]["train_reg"], rel=1e-5)
    assert a["seeds"][0] == b["seeds"][0]
    assert a["seeds"][1]["epochs"][-1] != a["seeds"][0]["epochs"][-1]
    assert [s["seed"] for s in a["seeds"]] == [0, 1] and a["train_samples"] == 16


def test_cli_writes_json_and_refuses_bad_input(run, mini_world, mini_version, quick_cache, tmp_path,
                                               capsys):
    from launch.cli import main

    out = tmp_path / "p" / "probe.json"
    base = ["probe", "--run", str(run), "--split", CACHE_SPLIT, "--train-split", CACHE_SPLIT]
    assert main([*base, "--epochs", "1", "--max-train-samples", "32", "--set", "loss.fused_target=soft",
                 "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["loss"]["fused_target"] == "soft" and len(result["seeds"][0]["epochs"]) == 2
    assert [p.name for p in out.parent.iterdir()] == ["probe.json"]  # no temporary left

    mtp = tmp_path / "mtp"  # an MTP run of one step from the same cache
    sets = [x for o in [*TINY_TRAINING, "train.max_steps=1", f"data.cache={json.dumps(str(quick_cache))}",
                        "model.arch=mtp", f'model.branch_layers=["{FULL}"]'] for x in ("--set", o)]
    assert main(["train", "--config", "tiny", "--dataroot", str(mini_world), "--version", mini_version,
                 "--out", str(mtp), *sets]) == 0
    bad = {
        ("--run", str(mtp)): "only ParallelNet",
        ("--set", "model.fusion_dim=8"): "add --init fresh",
        ("--set", "model.hidden=8"): "the branches are the run's",
        ("--set", "loss.fused_target=nope"): "loss.fused_target",
        ("--epochs", "-1"): "--epochs",
        ("--init", "nope"): "invalid choice",
        ("--run", str(tmp_path / "none")): "config.toml",
    }
    if not torch.cuda.is_available():
        bad[("--seed", "0", "--device", "cuda")] = "no CUDA device"
    for args, message in bad.items():
        out2 = tmp_path / "bad" / "p.json"
        cmd = [*base, *args, "--out", str(out2)]
        if args[0] == "--run":
            cmd = ["probe", *args, "--split", CACHE_SPLIT, "--out", str(out2)]
        capsys.readouterr()
        try:
            rc = main(cmd)
        except SystemExit as e:  # argparse's own refusal
            rc = e.code
        assert rc == 2, args
        assert message in capsys.readouterr().err, args
        assert not out2.parent.exists(), args
