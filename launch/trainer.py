"""Training runs of ParallelNet and the baselines in every layout: one process, ``--nproc N`` spawned
ranks, or one rank under torchrun.

    result = train(cfg, Path("runs/quick"))                  # datasets from cfg.data, this process
    result = train(cfg, Path("runs/bp2"), nproc=2)           # branch-parallel over 2 spawned gloo/NCCL ranks
    model, cfg = load_run_model("runs/quick", "best")

Every layout builds the same model with the same seed, places it (``LocalEngine`` in one process,
``FanInEngine`` on each rank, whose datasets rasterize only the layers of its own branches) and hands it
to ``launch.fit.fit``, the one training loop. A layout that cannot be built, a run folder that cannot be
used and a damaged or foreign ``last.pt`` are refused before any process starts, with the same error in
every layout. Under torchrun (``WORLD_SIZE > 1``) ``train`` is one rank (``launch/train.py`` is the
script torchrun starts); a restart by ``torchrun --max-restarts`` resumes from ``last.pt``.
"""

from __future__ import annotations

import dataclasses
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from rich.console import Console
from torch import nn
from torch.utils.data import Dataset

from data import dataset as D
from data.atomic import remove_temporaries
from launch.config import RunConfig, load_config, save_config
from launch.fit import (
    RunLog,
    TrainError,
    TrainResult,
    check_run_dir,
    fit,
    make_optimizer,
    read_resume_checkpoint,
)
from launch.gpu import autocast_context, prepare_model, resolve_channels_last
from parallel_backbones.checkpoint import check_arch, read_checkpoint
from parallel_backbones.distributed import (
    env_world_size,
    init_distributed,
    launch,
    setup_rank_logging,
    shutdown_distributed,
)
from parallel_backbones.engine import Engine, LocalEngine, ModelLoss, load_model_state
from parallel_backbones.model import build_model
from parallel_backbones.runner import FanInEngine

# the files a run folder holds (launch.fit's docstring)
RUN_FILES = ("config.toml", "metrics.jsonl", "best.pt", "last.pt")


# ------------------------------------------------------------------------------------------- building
def resolve_device(name: str) -> torch.device:
    """``train.device``: ``auto`` (CUDA when available), ``cpu``, ``cuda``, ``cuda:N``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TrainError(f"train.device={name!r} but no CUDA device is available; use train.device=cpu")
    return dev


def seed_everything(seed: int) -> None:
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
    ``branch_layers``: a rank's own)."""
    layers = list(branch_layers or cfg.model.branch_layers)
    raster = cfg.raster.to_raster_config()
    return D.build_dataset(cfg.data, raster, layers, split, dataroot, version, max_samples)


def default_datasets(cfg: RunConfig, branch_layers: list[str] | None = None) -> tuple[Dataset, Dataset]:
    """The run's train and validation sets (``DataConfig.splits``)."""
    tr, va = cfg.data.splits()
    d = cfg.data
    return (
        build_dataset(cfg, d.train_split or tr, max_samples=d.max_train_samples, branch_layers=branch_layers),
        build_dataset(cfg, d.val_split or va, max_samples=d.max_val_samples, branch_layers=branch_layers),
    )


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
    return build_model(cfg.model, lattice)


def local_engine(cfg: RunConfig, model: nn.Module, device: torch.device) -> LocalEngine:
    """``model`` (on ``device``, with the ``[gpu]`` settings applied) as this process's engine."""
    model = prepare_model(model.to(device), cfg.gpu, device)  # docs/gpu.md
    return LocalEngine(
        model, ModelLoss.of(model, cfg.loss), device, lambda: autocast_context(cfg.gpu, device)
    )


def load_run_model(
    run_dir: str | Path, which: str = "best", device: str | torch.device = "cpu",
    overrides: list[str] | None = None,
) -> tuple[nn.Module, RunConfig]:
    """The trained model of a run folder (``which``: ``best``, ``last`` or a checkpoint file name), in
    eval mode, and the run's config (with ``overrides``, ``key=value`` strings, applied: settings such as
    ``model.fusion_readout`` that change how the weights are read out, not the weights)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.toml").is_file():
        raise FileNotFoundError(
            f"{run_dir} has no config.toml; it is not a run folder written by `parallelnet train`"
        )
    cfg = load_config(str(run_dir / "config.toml"), overrides)
    path = run_dir / (which if which.endswith(".pt") else f"{which}.pt")
    ckpt = read_checkpoint(path)
    check_arch(ckpt["arch"], dataclasses.asdict(cfg.model), path)
    lattice = ckpt["model"].get("lattice") if cfg.model.arch == "covernet" else None
    model = build_model(cfg.model, lattice)
    load_model_state(model, ckpt["model"], str(path))
    return model.to(device).eval(), cfg


# -------------------------------------------------------------------------------------------- training
def train(
    cfg: RunConfig,
    out: str | Path,
    train_set: Dataset | None = None,
    val_set: Dataset | None = None,
    resume: bool = False,
    nproc: int = 1,
    console: Console | None = None,
) -> TrainResult | None:
    """Train ``cfg.model`` on ``train_set`` (default: ``cfg.data``'s train split), validating on ``val_set``
    each epoch, into the run folder ``out``; ``resume=True`` continues from ``out/last.pt``.

    ``nproc`` > 1 spawns that many local ranks (gloo on CPU, NCCL with one GPU each; the branch-parallel
    runner, ``model.arch=parallelnet`` only); under torchrun this process is one rank. -> the result
    (``None`` on ranks other than the writer under torchrun)."""
    out = Path(out)
    cfg.validate()
    resolve_channels_last(cfg.gpu)  # a rule: the same on every rank; recorded in config.toml
    if env_world_size() > 1:
        return run_rank(cfg, out, train_set, val_set, resume)
    if nproc < 1:
        raise TrainError(f"--nproc {nproc}: give 1 (this process) or more ranks")
    if nproc > 1:
        if cfg.model.arch != "parallelnet":
            raise TrainError(
                f"--nproc {nproc}: the branch-parallel runner trains model.arch=parallelnet; train "
                f"{cfg.model.arch!r} with --nproc 1"
            )
        cfg.dist.placement_for(len(cfg.model.branch_layers), nproc)  # a bad layout: refused here
    check_run_dir(out, resume)
    if resume:
        changes = check_resume_config(cfg, out)
        if changes and console is not None:
            console.print(f"resuming {out} with changed settings: {'; '.join(changes)}", highlight=False)
    # a damaged or foreign last.pt: the same error in every layout, before any rank starts
    checkpoint = read_resume_checkpoint(out, dataclasses.asdict(cfg.model)) if resume else None
    if nproc == 1:
        if cfg.train.threads > 0:
            torch.set_num_threads(cfg.train.threads)
        device = resolve_device(cfg.train.device)
        train_set, val_set = _datasets(cfg, train_set, val_set, cfg.model.branch_layers)
        seed_everything(cfg.train.seed)
        model = model_for_data(cfg, train_set)
        return _fit(
            local_engine(cfg, model, device), model, cfg, out, train_set, val_set, checkpoint, console
        )
    # what every rank would refuse, refused here once (the ranks check it again)
    if cfg.dist.backend != "gloo" and cfg.train.device != "auto":
        resolve_device(cfg.train.device)
    if train_set is None or val_set is None:
        check_data(cfg)
    launch(_rank_entry, nproc, (cfg, str(out), train_set, val_set, resume), cores=cfg.dist.cores or None)
    return _result_from_run(out)


def run_rank(
    cfg: RunConfig,
    out: str | Path,
    train_set: Dataset | None = None,
    val_set: Dataset | None = None,
    resume: bool = False,
) -> TrainResult | None:
    """One rank of a branch-parallel run; the environment (torchrun or ``launch``) names the rank.

    A restart by ``torchrun --max-restarts`` (``TORCHELASTIC_RESTART_COUNT > 0``) resumes from
    ``out/last.pt`` when it exists. Roles come from the device mesh at every start.
    """
    out = Path(out)
    cfg.validate()
    resolve_channels_last(cfg.gpu)
    if cfg.model.arch != "parallelnet":
        raise TrainError(f"the branch-parallel runner trains model.arch=parallelnet, not {cfg.model.arch!r}")
    d = cfg.dist
    placement = d.placement_for(len(cfg.model.branch_layers), env_world_size())  # before any work
    if int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")) > 0 and (out / "last.pt").is_file():
        resume = True
    check_run_dir(out, resume)
    device = "cpu" if d.backend == "gloo" else (None if cfg.train.device == "auto" else cfg.train.device)
    env = init_distributed(d.timeout_s, device=device, cores=d.cores or None)
    try:
        mesh = placement.build_mesh(env.device.type)
        role = placement.role_from_mesh(mesh)
        logger = setup_rank_logging(role.label)
        if cfg.train.threads > 0 and env.device.type == "cpu":
            torch.set_num_threads(cfg.train.threads)
        logger.info("%s; device %s, %d thread(s)", placement.describe(), env.device, torch.get_num_threads())
        dist.barrier()  # every rank checked the run folder before the writer creates files in it
        # each rank rasterizes only the layers of its own branches
        layers = [cfg.model.branch_layers[i] for i in role.branches] or [cfg.model.branch_layers[0]]
        train_set, val_set = _datasets(cfg, train_set, val_set, layers)
        seed_everything(cfg.train.seed)
        model = prepare_model(model_for_data(cfg, train_set).to(env.device), cfg.gpu, env.device)
        dp_group = mesh["dp"].get_group() if placement.dp > 1 else None
        loss = ModelLoss.of(model, cfg.loss).fan_in
        engine = FanInEngine(model, placement, role, loss, env.device, d.micro_batches, dp_group=dp_group)
        checkpoint = read_resume_checkpoint(out, dataclasses.asdict(cfg.model)) if resume else None
        return _fit(engine, model, cfg, out, train_set, val_set, checkpoint, None)
    finally:
        shutdown_distributed()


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


# changing these on --resume changes which samples the remaining steps see (or what they look like), so
# the resumed run would not be the run that was started: refused
RESUME_FIXED = (
    "train.batch_size", "train.seed", "data.version", "data.train_split", "data.val_split",
    "data.max_train_samples", "data.max_val_samples", "raster",
)


def check_resume_config(cfg: RunConfig, out: Path) -> list[str]:
    """Compare ``cfg`` with the config ``out`` was trained with (its ``config.toml``): a change of a
    ``RESUME_FIXED`` key is refused (``TrainError`` naming it); -> the other changed keys (``key: old ->
    new``), which the resumed run uses from its next step on."""
    saved = load_config(str(out / "config.toml")).to_dict()
    now = cfg.to_dict()
    changed = [
        (f"{section}.{key}", old, now[section][key])
        for section, values in saved.items()
        for key, old in values.items()
        if now[section][key] != old and not (section == "gpu" and key == "channels_last" and
                                             now[section][key] == "auto")  # resolved when the run started
    ]
    fixed = [(k, a, b) for k, a, b in changed if k in RESUME_FIXED or k.split(".")[0] in RESUME_FIXED]
    if fixed:
        what = ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in fixed)
        raise TrainError(
            f"cannot resume {out} with {what}: the remaining steps would see other samples than the run "
            "started with; keep the run's value, or start a new run with another --out"
        )
    return [f"{k}: {a!r} -> {b!r}" for k, a, b in changed]


def _datasets(
    cfg: RunConfig, train_set: Dataset | None, val_set: Dataset | None, layers: list[str]
) -> tuple[Dataset, Dataset]:
    if train_set is None or val_set is None:
        d_train, d_val = default_datasets(cfg, layers)
        train_set = d_train if train_set is None else train_set
        val_set = d_val if val_set is None else val_set
    if len(train_set) == 0:
        raise TrainError("the training set is empty; check data.dataroot / data.train_split")
    return train_set, val_set


def _fit(
    engine: Engine,
    model: nn.Module,
    cfg: RunConfig,
    out: Path,
    train_set: Dataset,
    val_set: Dataset,
    checkpoint: dict[str, Any] | None,
    console: Console | None,
) -> TrainResult | None:
    """The optimizer over the engine's parameters, the run folder's config, then the loop."""
    optimizer = make_optimizer(engine.named_parameters(), cfg.optim)
    if engine.is_writer:  # after the checkpoint check: a refused resume leaves config.toml as it was
        out.mkdir(parents=True, exist_ok=True)
        remove_temporaries(out, list(RUN_FILES))  # what a killed writer of this folder left
        if checkpoint is None:  # a new run into a folder that a run left before its first last.pt
            (out / "best.pt").unlink(missing_ok=True)
        save_config(cfg, out / "config.toml")
    val_loss = ModelLoss.for_validation(model, cfg.loss)
    return fit(engine, optimizer, cfg, out, train_set, val_set, val_loss, checkpoint, console)


def _rank_entry(cfg: RunConfig, out: str, train_set: Any, val_set: Any, resume: bool) -> None:
    run_rank(cfg, Path(out), train_set, val_set, resume)


def _result_from_run(out: Path) -> TrainResult:
    ckpt = read_checkpoint(out / "last.pt")
    last_val: dict[str, float] = {}
    for rec in RunLog.read(out / "metrics.jsonl"):
        if rec.get("kind") == "val":
            last_val = {k: v for k, v in rec.items() if k not in ("kind", "step", "epoch", "partial_epoch")}
    best = float(ckpt["extra"].get("best_value", float("inf")))
    return TrainResult(out, int(ckpt["step"]), int(ckpt["epoch"]), best, last_val)


__all__ = [
    "RESUME_FIXED",
    "TrainError",
    "TrainResult",
    "build_dataset",
    "check_data",
    "check_resume_config",
    "default_datasets",
    "load_run_model",
    "local_engine",
    "model_for_data",
    "resolve_device",
    "run_rank",
    "seed_everything",
    "train",
]
