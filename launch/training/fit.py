"""ONE training loop for every layout: ``fit`` drives an ``Engine`` (one process or branch-parallel ranks).

    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), device)     # or a FanInEngine on each rank
    optimizer = make_optimizer(engine.named_parameters(), cfg.optim)
    result = fit(engine, optimizer, cfg, Path("runs/quick"), train_set, val_set,
                 ModelLoss.for_validation(model, cfg.loss))      # launch.training.trainer.train does this

``fit`` knows nothing of the placement: every layout-specific step is an ``Engine`` method. Every process
of a job calls it with the same arguments; only ``engine.is_writer`` writes the run folder
(``launch.runs``). What a run folder holds, how ``best.pt`` is chosen and why a resumed run trains the same
numbers are in docs/training.md.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from rich.console import Console
from torch import nn
from torch.utils.data import Dataset

from data.atomic import describe_write_error
from data.dataset import epoch_batches, make_loader
from launch import runs
from launch.console import StepProgress
from launch.settings import OptimConfig
from launch.training import Preempted, TrainError, TrainResult
from launch.training.predict import validate
from launch.training.preemption import agreed_signal, signal_name, stop_signals
from launch.training.runlog import RunLog
from launch.training.trace import RunTrace
from parallel_backbones.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    check_arch,
    make_checkpoint,
    read_newest,
    save_keeping_previous,
    set_rng_state,
)
from parallel_backbones.engine import Engine, ModelLoss

if TYPE_CHECKING:  # pragma: no cover
    from launch.config import RunConfig

log = logging.getLogger("parallelnet.fit")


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


def read_resume_checkpoint(out: Path, arch: dict[str, Any],
                           say: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The newest complete checkpoint of ``out`` (``last.pt``, else the older ``last.prev.pt``: ``say`` gets
    the one-line warning naming both), checked against the model config ``arch`` (``CheckpointError``
    with the fix). Its path is under the key ``"loaded_from"``."""
    newest, older = runs.resume_checkpoints(out)
    ckpt, path, skipped = read_newest([newest, older])
    check_arch(ckpt["arch"], arch, path)
    if skipped and say is not None:
        why = skipped[0].removeprefix(f"{newest} ").split(";")[0]
        say(f"{newest} cannot be read ({why}); resuming from the older {older} (step {ckpt['step']})")
    ckpt["loaded_from"] = str(path)
    return ckpt


@dataclass
class RunState:
    """Where a run stands: ``step`` optimizer steps done, epoch ``epoch`` resumes at its batch ``batch``."""

    step: int = 0
    epoch: int = 0
    batch: int = 0
    best: float = math.inf
    best_epoch: int = -1  # the epoch whose validation gave ``best``
    stopped_early: bool = False  # train.patience ended the run
    elapsed_s: float = 0.0  # wall seconds of fit before this process started it (earlier attempts)
    signum: int = 0  # the stop signal every process agreed on (0: none)
    started: float = field(default_factory=time.perf_counter)
    last_val: dict[str, float] = field(default_factory=dict)

    def wall_s(self) -> float:
        """Wall seconds of training and validation so far, over every attempt of the run."""
        return self.elapsed_s + time.perf_counter() - self.started

    @classmethod
    def restored(cls, engine: Engine, optimizer: torch.optim.Optimizer, ckpt: dict[str, Any],
                 path: Path) -> RunState:
        """Load ``ckpt`` (a ``last.pt``) into the engine, the optimizer and the RNGs; -> its state."""
        try:
            engine.load_checkpoint_state(ckpt["model"], optimizer, ckpt["optimizer"])
        except CheckpointError as e:
            raise CheckpointError(f"{ckpt.get('loaded_from', path)}: {e}") from None
        set_rng_state(ckpt["rng"])
        extra = ckpt["extra"]
        return cls(
            step=ckpt["step"],
            epoch=ckpt["sampler"].get("epoch", ckpt["epoch"]),
            batch=ckpt["sampler"].get("batch", 0),
            best=float(extra.get("best_value", math.inf)),
            best_epoch=int(extra.get("best_epoch", -1)),
            stopped_early=bool(extra.get("stopped_early", False)),
            elapsed_s=float(extra.get("elapsed_s", 0.0)),
            last_val=dict(extra.get("last_val", {})),
        )


class _Fit:
    """The state and the named steps of one ``fit`` (every process calls each step; the writer writes)."""

    def __init__(self, engine: Engine, optimizer: torch.optim.Optimizer, cfg: RunConfig, out: Path,
                 train_set: Dataset, val_set: Dataset, val_loss: ModelLoss,
                 checkpoint: dict[str, Any] | None, console: Console) -> None:
        self.engine, self.optimizer, self.cfg, self.out = engine, optimizer, cfg, out
        self.train_set, self.val_set, self.val_loss, self.console = train_set, val_set, val_loss, console
        t = cfg.train
        self.st = (RunState() if checkpoint is None else
                   RunState.restored(engine, optimizer, checkpoint, runs.checkpoint_file(out, "last")))
        resume_step = None if checkpoint is None else self.st.step
        self.saved_step = resume_step  # the step last.pt holds
        self.log: RunLog | None = None
        if engine.is_writer:
            with self.writing(runs.metrics_file(out)):
                self.log = RunLog(out, resume_step, t.tensorboard)
        self.arch = dataclasses.asdict(cfg.model)
        self.selects = t.selects(cfg.data)
        n_batches = len(epoch_batches(len(train_set), t.batch_size, t.seed, 0))
        self.schedule_steps = t.epochs * n_batches  # the learning-rate schedule's length; max_steps cuts it
        self.total_steps = min(self.schedule_steps, t.max_steps) if t.max_steps else self.schedule_steps
        self.progress = StepProgress("train", console=console, enabled=t.progress and engine.is_writer,
                                     per_step=t.batch_size)
        self.task: Any = None
        # a resumed run that already reached max_steps, or that train.patience stopped
        self.stopped = (bool(t.max_steps) and self.st.step >= t.max_steps) or self.st.stopped_early
        self.skipped_warned = False
        self.window = (time.perf_counter(), 0)  # (start, samples) of the throughput window
        self.trace = RunTrace.of(t.trace_steps, engine, out / "trace")

    # -------------------------------------------------------------------------------------- the loop
    def run(self) -> None:
        """Epochs until ``train.epochs``, ``train.max_steps`` or ``train.patience`` ends the run."""
        self.say_if_nothing_to_train()
        with self.progress:
            self.task = self.progress.add_task(
                "train", total=self.total_steps, completed=min(self.st.step, self.total_steps), info=""
            )
            self.engine.train()
            self.window = (time.perf_counter(), 0)
            if not self.stopped and self.st.epoch < self.cfg.train.epochs:
                self.stop_if_asked(self.st.batch)  # a signal while the run started
            while self.st.epoch < self.cfg.train.epochs and not self.stopped:
                if self.train_epoch() or self.end_of_epoch():
                    break

    def train_epoch(self) -> bool:
        """The rest of epoch ``st.epoch``; -> True when ``train.max_steps`` stopped it part-way (validated
        and checkpointed where it stopped)."""
        t, st = self.cfg.train, self.st
        batches = epoch_batches(len(self.train_set), t.batch_size, t.seed, st.epoch)
        kept = self.batches_to_train(batches)
        loader = make_loader(self.train_set, [rows for _, rows in kept], self.cfg.data.num_workers,
                             t.seed * 7919 + st.epoch, pin_memory=self.engine.device.type == "cuda")
        for (bi, _), batch in zip(kept, self.trace.batches(loader), strict=True):  # data waits traced
            self.train_step(batch, bi, len(batches[bi]))
            if t.max_steps and st.step >= t.max_steps and bi + 1 < len(batches):
                self.validate(partial=True)
                self.save_last(st.epoch, bi + 1)
                self.stopped = True
                return True
            self.stop_if_asked(bi + 1)
            if t.checkpoint_every and st.step % t.checkpoint_every == 0 and bi + 1 < len(batches):
                self.save_last(st.epoch, bi + 1)  # a step checkpoint (the epoch's end writes its own)
        return False

    def stop_if_asked(self, next_batch: int | None) -> None:
        """A stop signal that any process received, agreed by all (one collective): ``last.pt`` at batch
        ``next_batch`` of this epoch (``None``: the one just written is it), a ``stop`` record, then
        ``Preempted``."""
        st = self.st
        st.signum = agreed_signal()
        if not st.signum:
            return
        if next_batch is not None:
            self.save_last(st.epoch, next_batch)
        name = signal_name(st.signum)
        if self.log is not None:
            with self.writing(self.log.path):
                self.log.write({"kind": "stop", "step": st.step, "epoch": st.epoch, "reason": "preempted",
                                "signal": name, "resumable": True, "elapsed_s": st.wall_s()})
        raise Preempted(f"preempted by {name} at step {st.step}: {runs.checkpoint_file(self.out, 'last')} "
                        f"holds it; continue with `parallelnet train --out {self.out} --resume`")

    @contextlib.contextmanager
    def writing(self, path: Path) -> Iterator[None]:
        """A write into the run folder: an ``OSError`` ends the run as ``WriteFailed`` (one line, the fix)."""
        try:
            yield
        except OSError as e:
            last = runs.checkpoint_file(self.out, "last")
            then = (f"{last} (step {self.saved_step}) is intact: `parallelnet train --out {self.out} "
                    "--resume` continues from it" if self.saved_step is not None else
                    "nothing to resume: start the run again")
            raise describe_write_error(e, getattr(e, "filename", None) or path, then) from e

    def end_of_epoch(self) -> bool:
        """Validate the finished epoch, select ``best.pt``, checkpoint ``last.pt``; -> True when the run
        ends here (``train.patience`` spent or ``train.max_steps`` reached)."""
        t, st = self.cfg.train, self.st
        st.batch = 0
        self.validate(partial=False)
        st.epoch += 1
        # only the writer holds the validation: every process takes its decision, or the others would
        # wait for a step that never comes
        st.stopped_early = bool(self.engine.share(self.patience_spent(st.epoch - 1)))
        self.save_last(st.epoch, 0)
        self.progress.update(self.task, info=f"val minADE_5 {st.last_val.get('minADE_5', float('nan')):.3f}")
        if st.stopped_early:
            if self.log is not None:
                with self.writing(self.log.path):
                    self.log.write({"kind": "stop", "step": st.step, "epoch": st.epoch - 1,
                                    "reason": f"no better {t.best_metric} for {t.patience} epochs",
                                    "best_epoch": st.best_epoch, "elapsed_s": st.wall_s()})
            return True
        if t.max_steps and st.step >= t.max_steps:
            return True
        if st.epoch < t.epochs:
            self.stop_if_asked(None)  # the last.pt just written is where it stops
        return False

    # ------------------------------------------------------------------------------------------ steps
    def batches_to_train(self, batches: list[list[int]]) -> list[tuple[int, list[int]]]:
        """(batch index, this process's rows) of the epoch's batches from ``st.batch`` on; a global batch
        smaller than the engine's data-parallel degree is skipped (every process agrees)."""
        engine = self.engine
        todo = [(bi, engine.shard(b)) for bi, b in enumerate(batches) if bi >= self.st.batch]
        kept = [(bi, rows) for bi, rows in todo if len(batches[bi]) >= engine.min_batch]
        if len(kept) < len(todo) and engine.is_writer and not self.skipped_warned:
            log.warning("skipping a final batch smaller than the %d data-parallel shards", engine.min_batch)
            self.skipped_warned = True
        return kept

    def train_step(self, batch: dict[str, Any], bi: int, global_batch: int) -> None:
        """One optimizer step at the scheduled learning rate; a non-finite loss checkpoints the state
        before the step and raises ``TrainError``."""
        st, optim = self.st, self.cfg.optim
        lr = optim.lr_at(st.step, self.schedule_steps)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        self.trace.start(st.step + 1)  # the timeline of train.trace_steps (a no-op on other steps)
        terms = self.engine.train_step(batch["images"], batch["state"], batch["target"],
                                       global_batch=global_batch)
        if not math.isfinite(terms["loss"]):
            self.save_last(st.epoch, bi)
            raise TrainError(
                f"loss is {terms['loss']} at step {st.step + 1}; lower optim.lr or set "
                "optim.grad_clip (last.pt holds the state before this step)"
            )
        if optim.grad_clip > 0:
            self.engine.clip_grad_norm(optim.grad_clip)
        self.optimizer.step()
        self.trace.stop()
        st.step += 1
        self.window = (self.window[0], self.window[1] + global_batch)
        self.log_step(terms, lr)
        self.progress.update(self.task, completed=min(st.step, self.total_steps))

    def log_step(self, terms: dict[str, float], lr: float) -> None:
        """A ``train`` record every ``train.log_every`` steps (and at step 1), with the samples/s since the
        last one."""
        st = self.st
        if self.log is None or not (st.step % self.cfg.train.log_every == 0 or st.step == 1):
            return
        now = time.perf_counter()
        sps = self.window[1] / max(now - self.window[0], 1e-9)
        self.window = (now, 0)
        with self.writing(self.log.path):
            self.log.write({"kind": "train", "step": st.step, "epoch": st.epoch, **terms, "lr": lr,
                            "samples_per_s": sps})
        self.progress.update(self.task, info=f"loss {terms['loss']:.3f}")

    def validate(self, partial: bool) -> None:
        """Validate the current weights (collective); the writer records the values and selects."""
        t, st = self.cfg.train, self.st
        metrics = validate(self.engine, self.val_set, self.val_loss, t.eval_batch_size or t.batch_size,
                           self.cfg.data.num_workers)
        self.engine.train()
        state = self.engine.checkpoint_state(None)
        if metrics is None or state is None or self.log is None:
            return
        st.last_val = metrics
        with self.writing(self.log.path):
            self.log.write({"kind": "val", "step": st.step, "epoch": st.epoch, "partial_epoch": partial,
                            **metrics, "elapsed_s": st.wall_s()})
        value = metrics.get(t.best_metric)
        if value is None:
            raise TrainError(
                f"train.best_metric={t.best_metric!r} is not a validation value; "
                f"choose one of {sorted(metrics)}"
            )
        self.select(value, state[0])

    def select(self, value: float, model_state: dict[str, Any]) -> None:
        """``best.pt``: the best validation so far (selecting runs), or the latest weights."""
        st, t, best = self.st, self.cfg.train, runs.checkpoint_file(self.out, "best")
        if self.selects and not (value < st.best or not best.exists()):
            return
        if value < st.best or not self.selects:
            st.best, st.best_epoch = value, st.epoch
        extra = {"best_value": value, t.best_metric: value, "best_metric": t.best_metric,
                 "selected_on": self.cfg.data.splits()[1] if self.selects else None}
        ckpt = make_checkpoint(None, self.arch, step=st.step, epoch=st.epoch, model_state=model_state,
                               extra=extra)
        with self.writing(best):
            atomic_torch_save(ckpt, best)

    def save_last(self, next_epoch: int, next_batch: int) -> None:
        """``last.pt``: everything needed to continue at batch ``next_batch`` of epoch ``next_epoch``."""
        state = self.engine.checkpoint_state(self.optimizer)
        if state is None:
            return
        st = self.st
        ckpt = make_checkpoint(
            None,
            self.arch,
            step=st.step,
            epoch=next_epoch,
            sampler={"epoch": next_epoch, "batch": next_batch, "seed": self.cfg.train.seed},
            extra={"best_value": st.best, "best_epoch": st.best_epoch, "stopped_early": st.stopped_early,
                   "elapsed_s": st.wall_s(), "last_val": st.last_val},
            model_state=state[0],
            optimizer_state=state[1],
        )
        last, previous = runs.resume_checkpoints(self.out)
        with self.writing(last):
            save_keeping_previous(ckpt, last, previous)
        self.saved_step = st.step

    def patience_spent(self, epoch: int) -> bool:
        """Early stopping: ``train.patience`` epochs since the best validation (selecting runs only)."""
        p = self.cfg.train.patience
        return self.selects and p > 0 and self.st.best_epoch >= 0 and epoch - self.st.best_epoch >= p

    def say_if_nothing_to_train(self) -> None:
        t, st = self.cfg.train, self.st
        if not ((self.stopped or st.epoch >= t.epochs) and self.engine.is_writer):
            return
        if st.stopped_early:
            why = f"train.patience={t.patience} stopped it at epoch {st.epoch}"
            self.console.print(f"{self.out}: nothing to train ({why})")
        else:
            why = f"step {st.step}, epoch {st.epoch}; train.epochs={t.epochs}, train.max_steps={t.max_steps}"
            self.console.print(f"{self.out}: nothing to train ({why}); raise --epochs or --max-steps to "
                               "continue")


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
    launched: dict[str, Any] | None = None,
) -> TrainResult | None:
    """Train with ``engine`` for ``cfg.train.epochs`` (or ``max_steps``), validating on ``val_set`` each
    epoch with ``val_loss`` (``ModelLoss.for_validation``), writing the run folder ``out`` (its
    ``config.toml`` is the caller's); ``checkpoint`` (``read_resume_checkpoint``) is the ``last.pt`` to
    continue from; ``launched`` is logged as this start's ``launch`` record. Every process of the job calls
    it with the same arguments (``engine.shard`` picks its share of each batch). SIGTERM / SIGUSR1 stop it
    at the next step with ``last.pt`` written (``Preempted``). -> the result on the writer, ``None``
    elsewhere.

    :raises TrainError: a non-finite loss (``last.pt`` holds the state before that step) or a
        ``train.best_metric`` that validation does not produce.
    :raises Preempted: a stop signal; ``WriteFailed``: a write into ``out`` failed (``last.pt`` intact).
    """
    run = _Fit(engine, optimizer, cfg, out, train_set, val_set, val_loss, checkpoint,
               console or Console(stderr=True))
    if run.log is not None and launched is not None:
        with run.writing(run.log.path):
            run.log.write({**launched, "step": run.st.step})
    try:
        with stop_signals():
            run.run()
    finally:
        if run.log is not None:
            with run.writing(run.log.path.parent):
                run.log.close()
    if not engine.is_writer:
        return None
    st = run.st
    return TrainResult(out, st.step, st.epoch, st.best, st.last_val)
