"""Configs, the single-process trainer (run folder, determinism, exact resume), the CLI, and overfitting."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch.utils.data import Dataset

from data.metrics import prediction_metrics
from launch.config import ConfigError, RunConfig, load_config, save_config
from launch.runs import RunFolderError
from launch.training.build import load_run_model, seed_everything
from launch.training.predict import validate
from launch.training.trainer import train
from parallel_backbones.checkpoint import CheckpointError
from parallel_backbones.engine import LocalEngine, ModelLoss, model_output
from parallel_backbones.model import build_model
from tests.settings import TINY_RUN_SEED, TINY_RUN_STEPS

S = 32
FULL = "drivable+lane+ped_crossing+walkway+agents"


class TensorSet(Dataset):
    """A small in-memory dataset with the PredictionDataset item contract (images uint8, state, target)."""

    def __init__(self, n: int, n_layers: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        self.images = torch.randint(0, 256, (n, n_layers, 3, S, S), dtype=torch.uint8, generator=g)
        self.state = torch.randn(n, 3, generator=g)
        t = torch.arange(1, 13).float()
        speed = 1 + 4 * torch.rand(n, 1, generator=g)
        turn = torch.randn(n, 1, generator=g)
        self.target = torch.stack([turn * (t / 12) ** 2 * 4, speed * t * 0.5], -1)

    def __len__(self) -> int:
        return len(self.target)

    def __getitem__(self, i: int) -> dict:
        return {"images": self.images[i], "state": self.state[i],
                "state_valid": torch.ones(3, dtype=torch.bool),
                "target": self.target[i], "instance_token": f"i{i}", "sample_token": f"s{i}"}


def _tiny(*extra: str) -> RunConfig:
    return load_config("tiny", [f"raster.image_size={S}", 'model.branch_layers=["drivable+lane", "agents"]',
                                "model.hidden=32", "model.fusion_heads=4", "model.fusion_layers=1",
                                "model.fusion_readout=top", "train.epochs=2", "loss.fallback=random", *extra])


def _lines(run: Path, kind: str) -> list[dict]:
    return [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["kind"] == kind]


# ------------------------------------------------------------------------------------------------ config
def test_presets_overrides_and_toml_roundtrip(tmp_path: Path) -> None:
    paper = load_config("paper")
    assert (paper.raster.image_size, len(paper.model.branch_layers), paper.optim.name, paper.optim.lr,
            paper.train.batch_size, paper.train.epochs) == (300, 4, "adam", 1e-4, 100, 20)
    quick = load_config("quick", ["train.epochs=3", 'model.branch_layers=["drivable"]', "loss.aux_weight=0"])
    assert quick.train.epochs == 3 and quick.model.branch_layers == ["drivable"]
    assert quick.loss.aux_weight == 0.0
    assert quick.model.image_size == quick.raster.image_size < 300
    save_config(quick, tmp_path / "c.toml")
    assert load_config(str(tmp_path / "c.toml")) == quick
    (tmp_path / "derived.toml").write_text('preset = "quick"\n[train]\nepochs = 5\n')
    d = load_config(str(tmp_path / "derived.toml"))
    assert d.train.epochs == 5 and d.model.width_mult == quick.model.width_mult


def test_config_errors_name_the_problem() -> None:
    with pytest.raises(ConfigError, match=r"unknown config key 'model\.widht_mult'.*'width_mult'"):
        load_config("quick", ["model.widht_mult=0.5"])
    with pytest.raises(ConfigError, match=r"unknown config key 'trian'.*'train'"):
        load_config("quick", ["trian.epochs=1"])
    with pytest.raises(ConfigError, match="must be an integer"):
        load_config("quick", ["train.epochs=many"])
    with pytest.raises(ConfigError, match="unknown preset 'fast'"):
        load_config("fast")
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config("quick", ["train.epochs"])


# ----------------------------------------------------------------------------------------------- trainer
def test_run_folder_and_best_checkpoint(tmp_path: Path) -> None:
    train_set, val_set = TensorSet(20, 2, 0), TensorSet(10, 2, 1)
    cfg = _tiny()
    res = train(cfg, tmp_path / "run", train_set, val_set)
    run = tmp_path / "run"
    files = sorted(p.name for p in run.iterdir())
    assert [f for f in files if not f.startswith("events.out.tfevents.")] == [
        "best.pt", "config.toml", "last.prev.pt", "last.pt", "metrics.jsonl"]
    assert len(files) == 6, "one TensorBoard event file beside metrics.jsonl"
    assert load_config(str(run / "config.toml")) == cfg
    tr, va = _lines(run, "train"), _lines(run, "val")
    assert [r["step"] for r in tr] == list(range(1, 7)) and res.step == 6 and res.epoch == 2
    assert {"loss", "fused", "aux", "branch_0", "branch_1", "samples_per_s", "lr"} <= set(tr[0])
    assert len(va) == 2
    assert {"val_loss", "minADE_5", "minADE_10", "MissRate_5", "MissRate_10", "minFDE_1"} <= set(va[0])
    model, cfg2 = load_run_model(run, "best")
    assert not model.training and cfg2 == cfg
    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), torch.device("cpu"))
    again = validate(engine, val_set, ModelLoss.for_validation(model, cfg.loss), 8)
    assert again["val_loss"] == pytest.approx(min(r["val_loss"] for r in va), rel=1e-5)
    with pytest.raises(RunFolderError, match="already holds a run"):
        train(cfg, run, train_set, val_set)


def test_same_seed_same_losses_and_exact_resume(tmp_path: Path) -> None:
    train_set, val_set = TensorSet(20, 2, 0), TensorSet(8, 2, 1)
    train(_tiny(), tmp_path / "a", train_set, val_set)
    train(_tiny(), tmp_path / "b", train_set, val_set)
    train(_tiny("train.seed=1"), tmp_path / "c", train_set, val_set)
    loss = lambda run: [r["loss"] for r in _lines(run, "train")]  # noqa: E731
    assert loss(tmp_path / "a") == loss(tmp_path / "b")
    assert loss(tmp_path / "a") != loss(tmp_path / "c")

    # stop in the middle of epoch 2 (step 4 of 6), then resume: the same losses, step for step
    train(_tiny("train.max_steps=4"), tmp_path / "r", train_set, val_set)
    assert [r["step"] for r in _lines(tmp_path / "r", "train")] == [1, 2, 3, 4]
    again = train(_tiny("train.max_steps=4"), tmp_path / "r", train_set, val_set, resume=True)
    assert again.step == 4, "resuming a run that reached max_steps trains no further"
    train(_tiny(), tmp_path / "r", train_set, val_set, resume=True)
    assert loss(tmp_path / "r") == loss(tmp_path / "a")
    full = [r for r in _lines(tmp_path / "a", "val")]
    resumed = [r for r in _lines(tmp_path / "r", "val") if not r["partial_epoch"]]
    assert [r["val_loss"] for r in resumed] == [r["val_loss"] for r in full]
    a = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["model"]
    r = torch.load(tmp_path / "r" / "last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], r[k]) for k in a)

    with pytest.raises(CheckpointError, match="num_modes"):
        train(_tiny("model.num_modes=4"), tmp_path / "r", train_set, val_set, resume=True)
    with pytest.raises(RunFolderError, match="cannot resume"):
        train(_tiny(), tmp_path / "nothing", train_set, val_set, resume=True)


@pytest.mark.parametrize("arch", ["mtp", "covernet"])
def test_baselines_train_and_reload(tmp_path: Path, arch: str) -> None:
    train_set, val_set = TensorSet(16, 1, 0), TensorSet(8, 1, 1)
    cfg = _tiny(f"model.arch={arch}", f'model.branch_layers=["{FULL}"]', "train.epochs=1")
    train(cfg, tmp_path / arch, train_set, val_set)
    model, _ = load_run_model(tmp_path / arch, "last")
    traj, logits = model(val_set.images[:4], val_set.state[:4])
    assert traj.shape == (4, 3, 12, 2) and logits.shape == (4, 3)
    if arch == "covernet":  # the trajectory set is the eps-cover of the training futures, saved in the run
        assert model.lattice.shape[1:] == (12, 2)
        d = torch.linalg.vector_norm(train_set.target[:, None] - model.lattice[None], dim=-1).amax(-1)
        assert bool((d.min(1).values <= cfg.model.covernet_eps + 1e-5).all())


# ------------------------------------------------------------------------------------------ real world
def test_the_script_trains_on_the_mini_world(tiny_run: Path, mini_world: Path, tmp_path: Path) -> None:
    """The session's tiny run is ``python launch/train.py`` with flags (tests/conftest.py): its folder
    records what the flags asked for, and an unknown key is refused before anything is written."""
    cfg = load_config(str(tiny_run / "config.toml"))
    assert (cfg.data.version, cfg.data.dataroot) == ("v1.0-mini", str(mini_world))
    assert (cfg.train.seed, cfg.train.epochs) == (TINY_RUN_SEED, TINY_RUN_STEPS // 2)
    assert [r["step"] for r in _lines(tiny_run, "train")] == list(range(1, TINY_RUN_STEPS + 1))
    assert (tiny_run / "best.pt").is_file() and (tiny_run / "last.pt").is_file()

    from launch.cli import main

    assert main(["train", "--config", "quick", "--set", "model.nope=1", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()


@pytest.mark.timeout(240)
def test_parallelnet_overfits_16_real_samples(mini_world: Path) -> None:
    """Devkit issue #561: MTP "will not even overfit 4 samples". ParallelNet must fit 16: minADE5 from
    ~8.5 m to under 0.8 m. (At this tiny size, 40 px and a 128-unit head, the fit does not keep improving
    and its best value moves with a few input pixels: 0.44 m, then 0.53 m after a rasterizer fix; the
    bound leaves a margin rather than asking for 0.5 m.)"""
    from launch.training.build import build_dataset

    cfg = load_config("quick", ["raster.image_size=40", "model.hidden=128", "loss.angle_scaling=none",
                                "model.fusion_readout=top",
                                'model.branch_layers=["drivable+lane", "lane+agents"]', "optim.lr=1e-3"])
    ds = build_dataset(cfg, "mini_train", dataroot=mini_world, version="v1.0-mini")
    items = [ds[i] for i in range(16)]
    batch = {k: torch.stack([it[k] for it in items]) for k in ("images", "state", "target")}
    assert float(batch["target"].norm(dim=-1).amax()) > 5, "the samples include moving agents"
    seed_everything(0)
    model = build_model(cfg.model)
    loss_fn = ModelLoss.of(model, cfg.loss)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    best = float("inf")
    for step in range(1, 401):
        model.train()
        loss, _ = loss_fn(model_output(model, batch["images"], batch["state"]), batch["target"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 25 == 0:
            model.eval()
            with torch.no_grad():
                traj, logits = model(batch["images"], batch["state"])
            best = min(best, prediction_metrics(traj, logits.softmax(-1), batch["target"])["minADE_5"])
            if best < 0.8:
                break
    assert best < 0.8, f"minADE5 {best:.3f} m after {step} steps"
