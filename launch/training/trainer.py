"""Training runs of ParallelNet and the baselines in every layout: one process, ``--nproc N`` spawned
ranks, or one rank under torchrun.

    result = train(cfg, Path("runs/quick"))                  # datasets from cfg.data, this process
    result = train(cfg, Path("runs/bp2"), nproc=2)           # branch-parallel over 2 spawned gloo/NCCL ranks

Every layout builds the same model with the same seed, places it (``LocalEngine`` in one process,
``FanInEngine`` on each rank, whose datasets rasterize only the layers of its own branches) and hands it
to ``launch.training.fit.fit``, the one training loop. A layout that cannot be built, a run folder that
cannot be used and a damaged or foreign ``last.pt`` are refused before any process starts, with the same
error in every layout. Under torchrun (``WORLD_SIZE > 1``) ``train`` is one rank (``launch/train.py`` is
the script torchrun starts); a restart by ``torchrun --max-restarts`` resumes from ``last.pt``.
"""

from __future__ import annotations

import dataclasses
import os
import shlex
import socket
import sys
import time
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from rich.console import Console
from torch import nn
from torch.utils.data import Dataset

from data.atomic import describe_write_error, remove_temporaries
from launch import runs
from launch.config import RunConfig, load_config, save_config
from launch.training import Preempted, TrainError, TrainResult
from launch.training.build import (
    check_data,
    local_engine,
    make_engine,
    model_for_data,
    resolve_device,
    run_datasets,
    seed_everything,
)
from launch.training.fit import fit, make_optimizer, read_resume_checkpoint
from launch.training.gpu import resolve_channels_last
from launch.training.preemption import stop_signals
from launch.training.resources import check_resources
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.distributed import (
    SPAWNED_ENV,
    JobPreempted,
    env_world_size,
    init_distributed,
    launch,
    rank_device,
    setup_rank_logging,
    shutdown_distributed,
)
from parallel_backbones.engine import Engine, ModelLoss

# changing these on --resume changes which samples the remaining steps see (or what they look like), so
# the resumed run would not be the run that was started: refused
RESUME_FIXED = (
    "train.batch_size", "train.seed", "data.version", "data.train_split", "data.val_split",
    "data.max_train_samples", "data.max_val_samples", "raster",
)


def train(
    cfg: RunConfig,
    out: str | Path,
    train_set: Dataset | None = None,
    val_set: Dataset | None = None,
    resume: bool = False,
    nproc: int = 1,
    console: Console | None = None,
) -> TrainResult | None:
    """Train ``cfg.model`` (a config from ``load_config``: validated) on ``train_set`` (default:
    ``cfg.data``'s train split), validating on ``val_set`` each epoch, into the run folder ``out``;
    ``resume=True`` continues from ``out/last.pt``.

    ``nproc`` > 1 spawns that many local ranks (gloo on CPU, NCCL with one GPU each; the branch-parallel
    runner, ``model.arch=parallelnet`` only); under torchrun this process is one rank. -> the result
    (``None`` on ranks other than the writer under torchrun).

    :raises TrainError, RunFolderError, PlacementError, CheckpointError: refused before any work (or a
        training that cannot continue, ``TrainError``)."""
    out = Path(out)
    if env_world_size() > 1:
        with stop_signals():
            return run_rank(cfg, out, train_set, val_set, resume)
    checkpoint = _refuse_before_start(cfg, out, resume, nproc, console)
    if nproc == 1:
        with stop_signals():  # from here: a signal while the data loads stops the run at its first step
            return _train_here(cfg, out, train_set, val_set, checkpoint, console)
    # what every rank would refuse, refused here once (the ranks check it again); not a CUDA context
    if rank_device(cfg.train.device, cfg.dist.backend) != "cpu":
        resolve_device(cfg.train.device)
    if train_set is None or val_set is None:
        check_data(cfg)
    check_resources(cfg, nproc, console)
    launched = launch_record(f"--nproc {nproc}", nproc)
    try:
        launch(_rank_entry, nproc, (cfg, str(out), train_set, val_set, resume, launched),
               cores=cfg.dist.cores or None)
    except JobPreempted as e:
        raise Preempted(f"{e}: continue with `parallelnet train --out {out} --resume`") from None
    return result_from_run(out)


def _train_here(cfg: RunConfig, out: Path, train_set: Dataset | None, val_set: Dataset | None,
                checkpoint: dict[str, Any] | None, console: Console | None) -> TrainResult | None:
    """The run in this one process."""
    resolve_channels_last(cfg.gpu)  # a rule: the same on every rank; recorded in config.toml
    if cfg.train.threads > 0:
        torch.set_num_threads(cfg.train.threads)
    device = resolve_device(cfg.train.device)
    train_set, val_set = run_datasets(cfg, train_set, val_set, cfg.model.branch_layers)
    seed_everything(cfg.train.seed)
    model = model_for_data(cfg, train_set)
    engine = local_engine(cfg, model, device)
    launched = launch_record("one process", 1)
    return fit_in_folder(engine, model, cfg, out, train_set, val_set, checkpoint, console, launched)


def _refuse_before_start(
    cfg: RunConfig, out: Path, resume: bool, nproc: int, console: Console | None
) -> dict[str, Any] | None:
    """Every check made before a process starts: the layout, the run folder, the resumed config and
    ``last.pt``; -> the checkpoint to resume from (``None`` for a new run)."""
    if nproc < 1:
        raise TrainError(f"--nproc {nproc}: give 1 (this process) or more ranks")
    if nproc > 1:
        if cfg.model.arch != "parallelnet":
            raise TrainError(
                f"--nproc {nproc}: the branch-parallel runner trains model.arch=parallelnet; train "
                f"{cfg.model.arch!r} with --nproc 1"
            )
        cfg.dist.placement_for(len(cfg.model.branch_layers), nproc)  # a bad layout: refused here
    runs.check_trainable(out, resume)
    if resume:
        changes = check_resume_config(cfg, out)
        if changes and console is not None:
            console.print(f"resuming {out} with changed settings: {'; '.join(changes)}", highlight=False)
    # a damaged or foreign last.pt: the same error in every layout, before any rank starts
    say = None if console is None else (lambda line: console.print(f"warning: {line}", highlight=False))
    return read_resume_checkpoint(out, dataclasses.asdict(cfg.model), say) if resume else None


def run_rank(
    cfg: RunConfig,
    out: str | Path,
    train_set: Dataset | None = None,
    val_set: Dataset | None = None,
    resume: bool = False,
    launched: dict[str, Any] | None = None,
) -> TrainResult | None:
    """One rank of a branch-parallel run; the environment (torchrun or ``launch``) names the rank.

    A restart by ``torchrun --max-restarts`` (``TORCHELASTIC_RESTART_COUNT > 0``) resumes from
    ``out/last.pt`` (or ``last.prev.pt``) when it exists. Roles come from the device mesh at every start.
    ``launched``: the run's ``launch`` record (default: this torchrun job's).
    """
    out = Path(out)
    resolve_channels_last(cfg.gpu)
    if cfg.model.arch != "parallelnet":
        raise TrainError(f"the branch-parallel runner trains model.arch=parallelnet, not {cfg.model.arch!r}")
    d = cfg.dist
    placement = d.placement_for(len(cfg.model.branch_layers), env_world_size())  # before any work
    restarted = int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")) > 0
    if restarted and any(p.is_file() for p in runs.resume_checkpoints(out)):
        resume = True
    runs.check_trainable(out, resume)
    env = init_distributed(d.timeout_s, device=cfg.train.device, cores=d.cores or None, backend=d.backend)
    try:
        mesh = placement.build_mesh("cuda" if env.backend == "nccl" else "cpu")  # the groups' backend
        role = placement.role_from_mesh(mesh)
        logger = setup_rank_logging(role.label)
        if cfg.train.threads > 0 and env.device.type == "cpu":
            torch.set_num_threads(cfg.train.threads)
        logger.info("%s; device %s, %d thread(s)", placement.describe(), env.device, torch.get_num_threads())
        dist.barrier()  # every rank checked the run folder before the writer creates files in it
        # each rank rasterizes only the layers of its own branches
        layers = [cfg.model.branch_layers[i] for i in role.branches] or [cfg.model.branch_layers[0]]
        train_set, val_set = run_datasets(cfg, train_set, val_set, layers)
        seed_everything(cfg.train.seed)
        model = model_for_data(cfg, train_set)
        engine = make_engine(cfg, model, env.device, placement, mesh)
        say = logger.warning if env.rank == 0 and os.environ.get(SPAWNED_ENV) != "1" else None  # once
        checkpoint = read_resume_checkpoint(out, dataclasses.asdict(cfg.model), say) if resume else None
        launched = {**(launched or launch_record("torchrun", env.world_size)), "layout": placement.describe()}
        return fit_in_folder(engine, model, cfg, out, train_set, val_set, checkpoint, None, launched)
    finally:
        shutdown_distributed()


def check_resume_config(cfg: RunConfig, out: Path) -> list[str]:
    """Compare ``cfg`` with the config ``out`` was trained with (its ``config.toml``): a change of a
    ``RESUME_FIXED`` key is refused (``TrainError`` naming it); -> the other changed keys (``key: old ->
    new``), which the resumed run uses from its next step on."""
    saved = load_config(str(runs.config_file(out))).to_dict()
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


def fit_in_folder(
    engine: Engine,
    model: nn.Module,
    cfg: RunConfig,
    out: Path,
    train_set: Dataset,
    val_set: Dataset,
    checkpoint: dict[str, Any] | None,
    console: Console | None,
    launched: dict[str, Any] | None = None,
) -> TrainResult | None:
    """The optimizer over the engine's parameters, the run folder's config, then the loop (``launched``:
    the ``launch`` record it logs)."""
    optimizer = make_optimizer(engine.named_parameters(), cfg.optim)
    if engine.is_writer:  # after the checkpoint check: a refused resume leaves config.toml as it was
        try:
            _prepare_folder(cfg, out, checkpoint)
        except OSError as e:
            raise describe_write_error(e, getattr(e, "filename", None) or out) from e
    val_loss = ModelLoss.for_validation(model, cfg.loss)
    return fit(engine, optimizer, cfg, out, train_set, val_set, val_loss, checkpoint, console, launched)


def _prepare_folder(cfg: RunConfig, out: Path, checkpoint: dict[str, Any] | None) -> None:
    """The writer's folder before the loop: temporaries of a killed writer removed, a damaged ``last.pt``
    that the run fell back from moved aside (so that the next checkpoint keeps the good older one), the
    config written."""
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out, list(runs.RUN_FILES))  # what a killed writer of this folder left
    last = runs.checkpoint_file(out, "last")
    if checkpoint is None:  # a new run into a folder that a run left before its first last.pt
        runs.checkpoint_file(out, "best").unlink(missing_ok=True)
    elif checkpoint.get("loaded_from", str(last)) != str(last) and last.exists():
        os.replace(last, last.with_name(last.name + ".damaged"))
    save_config(cfg, runs.config_file(out))


def launch_record(launcher: str, world_size: int) -> dict[str, Any]:
    """The ``launch`` record of this start of a run: how (``one process``, ``--nproc N``, ``torchrun``),
    the world size, the host, the command line (and torchrun's restart count and run id)."""
    record: dict[str, Any] = {"kind": "launch", "launcher": launcher, "world_size": world_size,
                              "layout": "one process" if world_size == 1 else "",
                              "host": socket.gethostname(), "command": shlex.join(sys.argv),
                              "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if "TORCHELASTIC_RUN_ID" in os.environ:
        record.update(restart=int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")),
                      max_restarts=int(os.environ.get("TORCHELASTIC_MAX_RESTARTS", "0")),
                      run_id=os.environ["TORCHELASTIC_RUN_ID"],
                      local_world_size=int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return record


def _rank_entry(cfg: RunConfig, out: str, train_set: Any, val_set: Any, resume: bool,
                launched: dict[str, Any]) -> None:
    with stop_signals():
        run_rank(cfg, Path(out), train_set, val_set, resume, launched)


def result_from_run(out: Path) -> TrainResult:
    """The ``TrainResult`` of a run folder that spawned ranks trained (from its ``last.pt`` and log)."""
    ckpt = read_checkpoint(runs.checkpoint_file(out, "last"))
    best = float(ckpt["extra"].get("best_value", float("inf")))
    return TrainResult(out, int(ckpt["step"]), int(ckpt["epoch"]), best, runs.last_validation(out))
