"""The run-config sections that ``launch/`` owns: ``[optim]``, ``[train]`` and ``[gpu]``.

They sit at the config floor (``launch.config`` composes them into ``RunConfig`` beside the lower floors'
sections), so the training loop, the trainer and the benchmarks read them without importing each other.
Each ``validate`` raises ``ValueError`` naming the key and the fix (``RunConfig.validate`` turns it into a
``ConfigError``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from data.dataset import DataConfig
from parallel_backbones.executors import BATCHED_AUTOCAST, EXECUTORS

SCHEDULES = ("constant", "cosine")
SELECTIONS = ("auto", "best", "last")
# what train.best_metric may name: validation values of every model where lower is better
BEST_METRICS = ("val_loss", *(f"{m}_{k}" for m in ("minADE", "minFDE", "MissRate") for k in (1, 5, 10)))


@dataclass
class OptimConfig:
    """The ``[optim]`` table: the optimizer (``launch.training.fit.make_optimizer``) and gradient clipping."""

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
    """The ``[train]`` table: what ``launch.training.fit.fit`` runs (epochs, batches, steps, logging,
    device, threads) and how ``best.pt`` is chosen (docs/training.md)."""

    epochs: int = 20
    batch_size: int = 100
    eval_batch_size: int = 0  # 0 -> batch_size
    max_steps: int = 0  # 0 = no limit (stop after `epochs`)
    seed: int = 0
    log_every: int = 10
    checkpoint_every: int = 500  # also write last.pt every N optimizer steps mid-epoch (0 = at epoch ends)
    best_metric: str = "val_loss"  # val_loss or a validation metric (minADE_5, MissRate_5, ...); lower wins
    selection: str = "auto"  # auto | best | last: how best.pt is chosen
    patience: int = 0  # stop after this many epochs without a better best_metric (0 = off; selection only)
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int = 0  # torch intra-op threads; 0 = torch default
    progress: bool = True
    tensorboard: bool = True  # TensorBoard event files beside metrics.jsonl (`tensorboard --logdir runs`)
    trace_steps: str = ""  # e.g. "3", "3,4" or "3-5": a per-rank timeline of these steps in RUN/trace/

    def validate(self) -> None:
        if self.batch_size < 1 or self.epochs < 0 or self.max_steps < 0:
            raise ValueError("train.batch_size must be >= 1, train.epochs and train.max_steps >= 0")
        if self.selection not in SELECTIONS:
            raise ValueError(f"train.selection={self.selection!r}; choose one of {list(SELECTIONS)}")
        if self.patience < 0:
            raise ValueError(f"train.patience={self.patience} must be >= 0 (0 = no early stopping)")
        if self.log_every < 1:
            raise ValueError(f"train.log_every={self.log_every} must be >= 1 (steps between train records)")
        if self.checkpoint_every < 0:
            raise ValueError(f"train.checkpoint_every={self.checkpoint_every} must be >= 0 (steps between "
                             "step checkpoints; 0 = at epoch ends only)")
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


@dataclass
class GpuConfig:
    """How one process runs the model (the ``[gpu]`` table, docs/gpu.md): the branch executor and the CUDA
    settings of single-process training and the benchmarks. None of it is architecture (checkpoints do not
    record it); CPU runs ignore ``channels_last`` = auto and ``compile`` stays off unless asked for."""

    branch_executor: str = "auto"  # auto | sequential | streams | batched (parallel_backbones.executors)
    channels_last: str = "auto"  # auto (= on, by rule: launch.training.gpu.resolve_channels_last) | on | off
    autocast: str = "off"  # off | bf16 (torch.autocast with bfloat16 around the training forward)
    compile: bool = False  # torch.compile the model's forward (one process) or each rank's stages
    compile_mode: str = "default"  # default | reduce-overhead | max-autotune
    cudnn_benchmark: bool = True  # CUDA: let cuDNN time its convolution algorithms (fixed shapes: faster)

    def validate(self) -> None:
        if self.branch_executor not in EXECUTORS:
            raise ValueError(
                f"gpu.branch_executor={self.branch_executor!r} is not valid; choose one of {list(EXECUTORS)}"
            )
        if self.channels_last not in ("auto", "on", "off"):
            raise ValueError(f"gpu.channels_last={self.channels_last!r}; choose auto, on or off")
        if self.autocast not in ("off", "bf16"):
            raise ValueError(
                f"gpu.autocast={self.autocast!r}; choose off or bf16 (fp16 would need a gradient scaler)"
            )
        if self.branch_executor == "batched" and self.autocast == "bf16":
            raise ValueError(BATCHED_AUTOCAST)
        if self.compile_mode not in ("default", "reduce-overhead", "max-autotune"):
            raise ValueError(
                f"gpu.compile_mode={self.compile_mode!r}; choose default, reduce-overhead or max-autotune"
            )
