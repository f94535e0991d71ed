"""What a run is built from: the device, the seeds, its datasets (``data.dataset.build_dataset`` with the
run's settings), its model (CoverNet's trajectory set from the training futures), its engine
(:func:`make_engine`, the one place an engine is assembled: the trainer, evaluation and the benchmarks use
it), a trained run's model read back, and the cheap data checks made before any rank starts."""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from data import dataset as D
from launch import runs
from launch.config import RunConfig, load_config
from launch.training import TrainError
from launch.training.gpu import autocast_factory, compile_mode, prepare_device, prepare_model
from parallel_backbones.checkpoint import check_arch, read_checkpoint
from parallel_backbones.engine import Engine, LocalEngine, ModelLoss, load_model_state
from parallel_backbones.model import build_model
from parallel_backbones.placement import Placement


def resolve_device(name: str) -> torch.device:
    """``train.device``: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N``; ``TrainError`` for
    CUDA without a device."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"train.device={name!r} but no CUDA device is available; use train.device=cpu")
    return dev


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global RNGs."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def build_dataset(
    cfg: RunConfig,
    split: str,
    dataroot: str | Path | None = None,
    version: str | None = None,
    max_samples: int = 0,
    branch_layers: list[str] | None = None,
) -> Dataset:
    """``data.dataset.build_dataset`` with the run's data, raster settings and branch layers (or
    ``branch_layers``: a rank's own); the state holds the agent's past when the model uses it."""
    layers = list(branch_layers or cfg.model.branch_layers)
    raster = cfg.raster.to_raster_config()
    return D.build_dataset(cfg.data, raster, layers, split, dataroot, version, max_samples,
                           history=cfg.model.uses_history)


def default_datasets(cfg: RunConfig, branch_layers: list[str] | None = None) -> tuple[Dataset, Dataset]:
    """The run's train and validation sets (``DataConfig.splits``)."""
    tr, va = cfg.data.splits()
    d = cfg.data
    return (
        build_dataset(cfg, d.train_split or tr, max_samples=d.max_train_samples, branch_layers=branch_layers),
        build_dataset(cfg, d.val_split or va, max_samples=d.max_val_samples, branch_layers=branch_layers),
    )


def run_datasets(
    cfg: RunConfig, train_set: Dataset | None, val_set: Dataset | None, layers: list[str]
) -> tuple[Dataset, Dataset]:
    """The given datasets, the missing ones built from ``cfg`` for ``layers``; ``TrainError`` for an
    empty training set."""
    if train_set is None or val_set is None:
        d_train, d_val = default_datasets(cfg, layers)
        train_set = d_train if train_set is None else train_set
        val_set = d_val if val_set is None else val_set
    if len(train_set) == 0:
        raise TrainError("the training set is empty; check data.dataroot / data.train_split")
    return train_set, val_set


def model_for_data(cfg: RunConfig, train_set: Dataset | None) -> nn.Module:
    """The model of ``cfg.model``; CoverNet's trajectory set is the greedy eps-cover of the training
    futures."""
    lattice = None
    if cfg.model.arch == "covernet":
        if train_set is None:
            raise TrainError("CoverNet needs the training set to build its trajectory set")
        from parallel_backbones.baselines import greedy_epsilon_cover  # the devkit's models: seconds

        futures = D.dataset_futures(train_set)
        m = cfg.model
        lattice = greedy_epsilon_cover(futures, m.covernet_eps, m.covernet_max_candidates, cfg.train.seed)
    return build_model(cfg.model, lattice, branch_executor=cfg.gpu.branch_executor)


def make_engine(
    cfg: RunConfig, model: nn.Module, device: torch.device, placement: Placement | None = None,
    mesh: object | None = None, train: bool = True, micro_batches: int | None = None,
) -> Engine:
    """``model`` placed as the run says: the one place an engine is assembled.

    Without ``placement``: the whole model in this process (``LocalEngine``, the ``[gpu]`` settings applied,
    compiled when ``gpu.compile``). With ``placement`` and its ``mesh`` (``Placement.build_mesh``): this
    rank's part of the fan-in (``FanInEngine``: ParallelNet's face of ``pb.distribute``'s runner, which
    compiles its stages itself), ``dist.micro_batches`` (or ``micro_batches``) and the dp group from the
    mesh. ``train=False``: no loss (inference only)."""
    prepare_device(cfg.gpu, device)
    loss = ModelLoss.of(model, cfg.loss)
    autocast = autocast_factory(cfg.gpu, device)
    if placement is None:
        model = prepare_model(model.to(device), cfg.gpu, device)  # docs/gpu.md
        return LocalEngine(model, loss, device, autocast)
    from parallel_backbones.runner import FanInEngine  # torch.distributed: only where ranks run

    role = placement.role_from_mesh(mesh)
    dp_group = mesh["dp"].get_group() if placement.dp > 1 else None  # type: ignore[index]
    model = prepare_model(model.to(device), cfg.gpu, device, compiled=False)
    m = micro_batches if micro_batches is not None else cfg.dist.micro_batches
    return FanInEngine(model, placement, role, loss.fan_in if train else None, device, m, dp_group=dp_group,
                       autocast=autocast, compile_mode=compile_mode(cfg.gpu) if train else None)


def local_engine(cfg: RunConfig, model: nn.Module, device: torch.device) -> Engine:
    """``make_engine`` in one process: ``model`` (on ``device``, the ``[gpu]`` settings applied)."""
    return make_engine(cfg, model, device)


def load_run_model(
    run_dir: str | Path, which: str = "best", device: str | torch.device = "cpu",
    overrides: list[str] | None = None,
) -> tuple[nn.Module, RunConfig]:
    """The trained model of a run folder (``which``: ``best``, ``last`` or a checkpoint file name), in
    eval mode, and the run's config (with ``overrides``, ``key=value`` strings, applied: settings such as
    ``model.fusion_readout`` that change how the weights are read out, not the weights).

    :raises FileNotFoundError: the folder has no ``config.toml``; ``CheckpointError`` for a damaged or
        foreign checkpoint."""
    run_dir = Path(run_dir)
    if not runs.config_file(run_dir).is_file():
        raise FileNotFoundError(
            f"{run_dir} has no config.toml; it is not a run folder written by `parallelnet train`"
        )
    cfg = load_config(str(runs.config_file(run_dir)), overrides)
    path = runs.checkpoint_file(run_dir, which)
    ckpt = read_checkpoint(path)
    saved = {"state_history": False, **ckpt["arch"]}  # written before model.state_history existed
    check_arch(saved, dataclasses.asdict(cfg.model), path)
    lattice = ckpt["model"].get("lattice") if cfg.model.arch == "covernet" else None
    model = build_model(cfg.model, lattice, branch_executor=cfg.gpu.branch_executor)
    load_model_state(model, ckpt["model"], str(path))
    return model.to(device).eval(), cfg


def check_data(cfg: RunConfig) -> None:
    """Refuse, before any work, a dataroot without the devkit's files or a raster cache that is missing or
    holds other data (``DatarootError``, ``CacheError``: the message names the fix); cheap checks only
    (files and the cache's manifest), the splits' samples are read by whoever builds the datasets."""
    from data.cache import open_cache
    from data.nuscenes_io import validate_dataroot

    d = cfg.data
    validate_dataroot(d.dataroot, d.version)
    if d.cache:
        raster = cfg.raster.to_raster_config()
        for split in dict.fromkeys(d.splits()):
            open_cache(Path(d.cache) / split, config=raster, dataroot=d.dataroot, version=d.version,
                       split=split, verify="size")
