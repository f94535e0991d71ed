"""ONE training loop for every layout: ``fit`` drives an ``Engine`` (one process or branch-parallel ranks).

    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), device)     # or a FanInEngine on each rank
    optimizer = make_optimizer(engine.named_parameters(), cfg.optim)
    result = fit(engine, optimizer, cfg, Path("runs/quick"), train_set, val_set,
                 ModelLoss.for_validation(model, cfg.loss))      # launch.trainer.train does all of this

``fit`` holds the epochs, ``train.max_steps``, exact resume, logging, validation, the best and last
checkpoints and the progress bar; it knows nothing of the placement (every layout-specific step is an
``Engine`` method). Every process of a job calls it; only ``engine.is_writer`` writes.

A run folder holds ``config.toml`` (the resolved config), ``metrics.jsonl`` (one JSON object a line:
``{"kind": "train", "step", "epoch", "loss", <loss terms>, "lr", "samples_per_s"}`` every
``train.log_every`` steps and ``{"kind": "val", "step", "epoch", "partial_epoch", "val_loss", "minADE_5",
...}`` after each epoch, with the fusion diagnostics of ``launch.predict.validation_metrics``; ``{"kind":
"stop", ...}`` when ``train.patience`` ends the run), ``best.pt`` and ``last.pt`` (everything needed to
resume), all written atomically.

Selection: validation runs on ``DataConfig.splits()[1]`` - ``train_val`` for ``v1.0-trainval``, never the
reported ``val`` unless asked for. With ``train.selection = "auto"`` (default) ``best.pt`` holds the
lowest ``train.best_metric`` on that split, and ``train.patience`` epochs without a better value stop the
run; when the validation split is the reported one (``v1.0-mini``: ``mini_val``; or ``data.val_split=val``)
``auto`` selects nothing: ``best.pt`` is the latest epoch's weights and patience is off, so nothing is
chosen on the numbers that get reported. ``best`` / ``last`` force either. ``best.pt`` records the split it
was chosen on (``extra["selected_on"]``, ``None`` for the latest weights); ``evaluate`` and ``compare``
read it. The learning rate follows ``optim.schedule`` (constant, or cosine to 0 over ``train.epochs``,
after ``optim.warmup_steps`` of linear warm-up) as a function of the step alone.

Determinism: the data order of epoch ``e`` is ``data.dataset.epoch_batches`` (a function of the seed and
the epoch only); model initialisation and the random best-mode fallback use the global torch RNG seeded
with ``train.seed``. ``last.pt`` stores the model, the optimizer (name-keyed), step, epoch, position in the
epoch and all RNG states; validation runs under a saved-and-restored RNG state and with the deterministic
best-mode fallback (``closest``, whatever ``loss.fallback`` says, so a validation value depends on the
model only), so a run stopped by ``train.max_steps`` and resumed gives the same losses, step for step, as
one uninterrupted run (same machine, same thread count), in any layout.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from torch import nn
from torch.utils.data import Dataset

from data.atomic import append_jsonl, atomic_write_text, read_jsonl
from data.dataset import DataConfig, epoch_batches, make_loader
from launch.predict import validate
from parallel_backbones.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    check_arch,
    make_checkpoint,
    read_checkpoint,
    set_rng_state,
)
from parallel_backbones.engine import Engine, ModelLoss

if TYPE_CHECKING:  # pragma: no cover
    from launch.config import RunConfig

log = logging.getLogger("parallelnet.fit")
SCHEDULES = ("constant", "cosine")
SELECTIONS = ("auto", "best", "last")
# what train.best_metric may name: validation values of every model where lower is better (fit's _Run)
BEST_METRICS = ("val_loss", *(f"{m}_{k}" for m in ("minADE", "minFDE", "MissRate") for k in (1, 5, 10)))


@dataclass
class OptimConfig:
    """The ``[optim]`` table: the optimizer (:func:`make_optimizer`) and gradient clipping."""

    name: str = "adam"  # adam | adamw | sgd
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    momentum: float = 0.9  # sgd only
    grad_clip: float = 0.0  # max gradient norm; 0 = off
    schedule: str = "constant"  # constant | cosine (from lr to 0 over train.epochs; max_steps only cuts)
    warmup_steps: int = 0  # linear warm-up from lr / warmup_steps

    def validate(self) -> None:
        if self.name not in ("adam", "adamw", "sgd"):
            raise ValueError(f"optim.name={self.name!r}; choose adam, adamw or sgd")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"optim.schedule={self.schedule!r}; choose one of {list(SCHEDULES)}")
        if self.warmup_steps < 0:
            raise ValueError(f"optim.warmup_steps={self.warmup_steps} must be >= 0")
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"optim.betas={self.betas} must be two numbers in [0, 1), e.g. [0.9, 0.999]")
        for key in ("lr", "weight_decay", "momentum", "grad_clip"):
            if getattr(self, key) < 0:
                raise ValueError(f"optim.{key}={getattr(self, key)} must be >= 0")

    def lr_at(self, step: int, total_steps: int) -> float:
        """The learning rate of optimizer step ``step`` (0-based) of a run of ``total_steps`` steps: a
        function of the step alone, so a resumed run follows the same schedule."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        if self.schedule == "cosine" and total_steps > self.warmup_steps:
            done = min(step - self.warmup_steps, total_steps - self.warmup_steps)
            return self.lr * 0.5 * (1.0 + math.cos(math.pi * done / (total_steps - self.warmup_steps)))
        return self.lr


@dataclass
class TrainConfig:
    """The ``[train]`` table: what :func:`fit` runs (epochs, batches, steps, logging, device, threads)."""

    epochs: int = 20
    batch_size: int = 100
    eval_batch_size: int = 0  # 0 -> batch_size
    max_steps: int = 0  # 0 = no limit (stop after `epochs`)
    seed: int = 0
    log_every: int = 10
    best_metric: str = "val_loss"  # val_loss or a validation metric (minADE_5, MissRate_5, ...); lower wins
    selection: str = "auto"  # auto | best | last: how best.pt is chosen (see fit's docstring)
    patience: int = 0  # stop after this many epochs without a better best_metric (0 = off; selection only)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int = 0  # torch intra-op threads; 0 = torch default
    progress: bool = True

    def validate(self) -> None:
        if self.batch_size < 1 or self.epochs < 0 or self.max_steps < 0:
            raise ValueError("train.batch_size must be >= 1, train.epochs and train.max_steps >= 0")
        if self.selection not in SELECTIONS:
            raise ValueError(f"train.selection={self.selection!r}; choose one of {list(SELECTIONS)}")
        if self.patience < 0:
            raise ValueError(f"train.patience={self.patience} must be >= 0 (0 = no early stopping)")
        if self.log_every < 1:
            raise ValueError(f"train.log_every={self.log_every} must be >= 1 (steps between train records)")
        if self.eval_batch_size < 0:
            raise ValueError(
                f"train.eval_batch_size={self.eval_batch_size} must be >= 1, or 0 for train.batch_size"
            )
        if self.threads < 0:
            raise ValueError(f"train.threads={self.threads} must be >= 0 (0 = torch's default)")
        if self.best_metric not in BEST_METRICS:
            raise ValueError(
                f"train.best_metric={self.best_metric!r} is not a validation value; choose one of "
                f"{list(BEST_METRICS)} (lower is better)"
            )

    def selects(self, data: DataConfig) -> bool:
        """Whether validation chooses ``best.pt`` (and may stop the run early): ``best`` always, ``auto``
        unless the validation split is the reported one (``val``, ``mini_val``), ``last`` never."""
        return self.selection == "best" or (self.selection == "auto" and not data.selects_on_reported_split())


class TrainError(RuntimeError):
    """A training run that cannot start or continue (with the fix in the message)."""


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    epoch: int
    best_value: float
    last_val: dict[str, float]


def make_optimizer(
    named_parameters: Iterable[tuple[str, nn.Parameter]], cfg: OptimConfig
) -> torch.optim.Optimizer:
    """The ``[optim]`` optimizer over the trainable parameters among ``named_parameters`` (in order)."""
    params = [p for _, p in named_parameters if p.requires_grad]
    if cfg.name == "adam":
        return torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    if cfg.name == "adamw":
        return torch.optim.AdamW(params, lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay)
    return torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum, weight_decay=cfg.weight_decay)


def check_run_dir(out: Path, resume: bool) -> None:
    """A new run needs a folder without a checkpointed run in it (no ``last.pt``; what a run that stopped
    before its first checkpoint left is replaced); ``resume`` needs its ``last.pt`` (``TrainError``)."""
    if resume:
        if not (out / "last.pt").is_file():
            early = (out / "metrics.jsonl").exists()
            stopped = " (the run stopped before its first checkpoint)" if early else ""
            raise TrainError(
                f"cannot resume: {out / 'last.pt'} does not exist{stopped}; start the run again without "
                "--resume (a folder without last.pt is reused)"
            )
    elif (out / "last.pt").exists():
        raise TrainError(
            f"run folder {out} already holds a run; pass --resume to continue it or choose another --out"
        )
    # a folder without last.pt holds no run that can continue (one that stopped before its first
    # checkpoint): a new run replaces its metrics.jsonl and best.pt


def read_resume_checkpoint(out: Path, arch: dict[str, Any]) -> dict[str, Any]:
    """``out/last.pt``, checked against the model config ``arch`` (``CheckpointError`` with the fix)."""
    ckpt = read_checkpoint(out / "last.pt")
    check_arch(ckpt["arch"], arch, out / "last.pt")
    return ckpt


class RunLog:
    """``metrics.jsonl``: one JSON record a line. Resuming at ``resume_step`` drops the lines written after
    that checkpoint (they are trained again); a new run starts it empty."""

    def __init__(self, path: Path, resume_step: int | None) -> None:
        self.path = path
        if resume_step is not None and path.exists():  # (a line cut short by a kill is dropped too)
            keep = [r for r in read_jsonl(path) if r.get("step", 0) <= resume_step]
            atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in keep))
        elif resume_step is None:
            atomic_write_text(path, "")

    def write(self, record: dict[str, Any]) -> None:
        append_jsonl(self.path, record)

    @staticmethod
    def read(path: Path) -> list[dict[str, Any]]:
        """The records of a run's ``metrics.jsonl`` (``data.atomic.read_jsonl``)."""
        return read_jsonl(path)


@dataclass
class _State:
    """Where a run stands: ``step`` optimizer steps done, epoch ``epoch`` resumes at its batch ``batch``."""

    step: int = 0
    epoch: int = 0
    batch: int = 0
    best: float = math.inf
    best_epoch: int = -1  # the epoch whose validation gave ``best``
    stopped_early: bool = False  # train.patience ended the run
    elapsed_s: float = 0.0  # wall seconds of fit before this process started it (earlier attempts)
    started: float = field(default_factory=time.perf_counter)

    def wall_s(self) -> float:
        """Wall seconds of training and validation so far, over every attempt of the run."""
        return self.elapsed_s + time.perf_counter() - self.started
    last_val: dict[str, float] = field(default_factory=dict)


class _Run:
    """The checkpoints and validation of one ``fit`` (every process calls each method; the writer writes)."""

    def __init__(
        self,
        engine: Engine,
        optimizer: torch.optim.Optimizer,
        cfg: RunConfig,
        out: Path,
        val_set: Dataset,
        val_loss: ModelLoss,
        st: _State,
        log_file: RunLog | None,
    ) -> None:
        self.engine, self.optimizer, self.cfg, self.out, self.val_set = engine, optimizer, cfg, out, val_set
        self.st, self.log_file = st, log_file
        self.arch = dataclasses.asdict(cfg.model)
        self.val_loss = val_loss
        self.val_split = cfg.data.splits()[1]
        self.selects = cfg.train.selects(cfg.data)

    def save_last(self, next_epoch: int, next_batch: int) -> None:
        state = self.engine.checkpoint_state(self.optimizer)
        if state is None:
            return
        t = self.cfg.train
        ckpt = make_checkpoint(
            None,
            self.arch,
            step=self.st.step,
            epoch=next_epoch,
            sampler={"epoch": next_epoch, "batch": next_batch, "seed": t.seed},
            extra={"best_value": self.st.best, "best_epoch": self.st.best_epoch,
                   "stopped_early": self.st.stopped_early, "elapsed_s": self.st.wall_s()},
            model_state=state[0],
            optimizer_state=state[1],
        )
        atomic_torch_save(ckpt, self.out / "last.pt")

    def validate(self, epoch: int, partial: bool) -> None:
        t, st = self.cfg.train, self.st
        metrics = validate(
            self.engine,
            self.val_set,
            self.val_loss,
            t.eval_batch_size or t.batch_size,
            self.cfg.data.num_workers,
        )
        self.engine.train()
        state = self.engine.checkpoint_state(None)
        if metrics is None or state is None or self.log_file is None:
            return
        st.last_val = metrics
        self.log_file.write(
            {"kind": "val", "step": st.step, "epoch": epoch, "partial_epoch": partial, **metrics,
             "elapsed_s": st.wall_s()}
        )
        value = metrics.get(t.best_metric)
        if value is None:
            raise TrainError(
                f"train.best_metric={t.best_metric!r} is not a validation value; "
                f"choose one of {sorted(metrics)}"
            )
        # best.pt: the best validation so far, or (no selection) the latest weights
        if not self.selects or value < st.best or not (self.out / "best.pt").exists():
            if value < st.best or not self.selects:
                st.best, st.best_epoch = value, epoch
            ckpt = make_checkpoint(
                None,
                self.arch,
                step=st.step,
                epoch=epoch,
                model_state=state[0],
                extra={
                    "best_value": value,
                    t.best_metric: value,
                    "selected_on": self.val_split if self.selects else None,
                    "best_metric": t.best_metric,
                },
            )
            atomic_torch_save(ckpt, self.out / "best.pt")

    def patience_spent(self, epoch: int) -> bool:
        """Early stopping: ``train.patience`` epochs since the best validation (selecting runs only)."""
        p = self.cfg.train.patience
        return self.selects and p > 0 and self.st.best_epoch >= 0 and epoch - self.st.best_epoch >= p


def _restore(engine: Engine, optimizer: torch.optim.Optimizer, ckpt: dict[str, Any], path: Path) -> _State:
    try:
        engine.load_checkpoint_state(ckpt["model"], optimizer, ckpt["optimizer"])
    except CheckpointError as e:
        raise CheckpointError(f"{path}: {e}") from None
    set_rng_state(ckpt["rng"])
    return _State(
        step=ckpt["step"],
        epoch=ckpt["sampler"].get("epoch", ckpt["epoch"]),
        batch=ckpt["sampler"].get("batch", 0),
        best=float(ckpt["extra"].get("best_value", math.inf)),
        best_epoch=int(ckpt["extra"].get("best_epoch", -1)),
        stopped_early=bool(ckpt["extra"].get("stopped_early", False)),
        elapsed_s=float(ckpt["extra"].get("elapsed_s", 0.0)),
    )


def fit(
    engine: Engine,
    optimizer: torch.optim.Optimizer,
    cfg: RunConfig,
    out: Path,
    train_set: Dataset,
    val_set: Dataset,
    val_loss: ModelLoss,
    checkpoint: dict[str, Any] | None = None,
    console: Console | None = None,
) -> TrainResult | None:
    """Train with ``engine`` for ``cfg.train.epochs`` (or ``max_steps``), validating on ``val_set`` each
    epoch with ``val_loss`` (``ModelLoss.for_validation``), writing the run folder ``out`` (its
    ``config.toml`` is the caller's); ``checkpoint`` (``read_resume_checkpoint``) is the ``last.pt`` to
    continue from. Every process of the job calls it with the same arguments (``engine.shard`` picks its
    share of each batch). -> the result on the writer, ``None`` elsewhere."""
    t = cfg.train
    st = _State() if checkpoint is None else _restore(engine, optimizer, checkpoint, out / "last.pt")
    resume_step = None if checkpoint is None else st.step
    log_file = RunLog(out / "metrics.jsonl", resume_step) if engine.is_writer else None
    run = _Run(engine, optimizer, cfg, out, val_set, val_loss, st, log_file)
    n_batches = len(epoch_batches(len(train_set), t.batch_size, t.seed, 0))
    schedule_steps = t.epochs * n_batches  # the learning-rate schedule's length; max_steps only cuts it
    total_steps = min(schedule_steps, t.max_steps) if t.max_steps else schedule_steps
    console = console or Console(stderr=True)
    progress = Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not (t.progress and engine.is_writer),
        transient=False,
    )
    # a resumed run that already reached max_steps, or that train.patience stopped
    stopped = (bool(t.max_steps) and st.step >= t.max_steps) or st.stopped_early
    if (stopped or st.epoch >= t.epochs) and engine.is_writer:
        why = (f"train.patience={t.patience} stopped it at epoch {st.epoch}" if st.stopped_early else
               f"step {st.step}, epoch {st.epoch}; train.epochs={t.epochs}, train.max_steps={t.max_steps}")
        console.print(f"{out}: nothing to train ({why}); raise --epochs or --max-steps to continue"
                      if not st.stopped_early else f"{out}: nothing to train ({why})")
    skipped_warned = False
    with progress:
        task = progress.add_task("train", total=total_steps, completed=min(st.step, total_steps), info="")
        engine.train()
        win_t, win_n = time.perf_counter(), 0
        while st.epoch < t.epochs and not stopped:
            batches = epoch_batches(len(train_set), t.batch_size, t.seed, st.epoch)
            # a global batch smaller than the engine's data-parallel degree is skipped (every process agrees)
            todo = [(bi, engine.shard(b)) for bi, b in enumerate(batches) if bi >= st.batch]
            kept = [(bi, rows) for bi, rows in todo if len(batches[bi]) >= engine.min_batch]
            if len(kept) < len(todo) and engine.is_writer and not skipped_warned:
                log.warning(
                    "skipping a final batch smaller than the %d data-parallel shards", engine.min_batch
                )
                skipped_warned = True
            loader = make_loader(
                train_set, [rows for _, rows in kept], cfg.data.num_workers, t.seed * 7919 + st.epoch
            )
            for (bi, _), batch in zip(kept, loader, strict=True):
                g_size = len(batches[bi])
                lr = cfg.optim.lr_at(st.step, schedule_steps)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                optimizer.zero_grad(set_to_none=True)
                terms = engine.train_step(
                    batch["images"], batch["state"], batch["target"], global_batch=g_size
                )
                if not math.isfinite(terms["loss"]):
                    run.save_last(st.epoch, bi)
                    raise TrainError(
                        f"loss is {terms['loss']} at step {st.step + 1}; lower optim.lr or set "
                        "optim.grad_clip (last.pt holds the state before this step)"
                    )
                if cfg.optim.grad_clip > 0:
                    engine.clip_grad_norm(cfg.optim.grad_clip)
                optimizer.step()
                st.step += 1
                win_n += g_size
                if log_file is not None and (st.step % t.log_every == 0 or st.step == 1):
                    now = time.perf_counter()
                    sps = win_n / max(now - win_t, 1e-9)
                    win_t, win_n = now, 0
                    log_file.write(
                        {
                            "kind": "train",
                            "step": st.step,
                            "epoch": st.epoch,
                            **terms,
                            "lr": lr,
                            "samples_per_s": sps,
                        }
                    )
                    progress.update(task, info=f"loss {terms['loss']:.3f}  {sps:.1f} samples/s")
                progress.update(task, completed=min(st.step, total_steps))
                if t.max_steps and st.step >= t.max_steps and bi + 1 < len(batches):
                    run.validate(st.epoch, partial=True)
                    run.save_last(st.epoch, bi + 1)
                    stopped = True
                    break
            if stopped:
                break
            st.batch = 0
            run.validate(st.epoch, partial=False)
            st.epoch += 1
            # only the writer holds the validation: every process takes its decision, or the others
            # would wait for a step that never comes
            st.stopped_early = bool(engine.share(run.patience_spent(st.epoch - 1)))
            run.save_last(st.epoch, 0)
            progress.update(task, info=f"val minADE_5 {st.last_val.get('minADE_5', float('nan')):.3f}")
            if st.stopped_early:
                if log_file is not None:
                    log_file.write({"kind": "stop", "step": st.step, "epoch": st.epoch - 1,
                                    "reason": f"no better {t.best_metric} for {t.patience} epochs",
                                    "best_epoch": st.best_epoch, "elapsed_s": st.wall_s()})
                break
            if t.max_steps and st.step >= t.max_steps:
                break
    if not engine.is_writer:
        return None
    return TrainResult(out, st.step, st.epoch, st.best, st.last_val)
