"""The benchmarks' harness: layouts, the benchmarked config and batch, one layout's step built on a rank,
step timing, traces, summaries, the machine record (``launch.benchmarks.rounds`` runs them).

Every layout trains (or infers) the same model at the same **global** batch on the same synthetic batch
(random uint8 rasters: data loading and rasterization are excluded, see ``bench raster``). Steps are
timed on rank 0 (``launch.training.gpu.StepTimer``: CUDA events on a CUDA device).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from data.atomic import atomic_write_json
from launch.config import RunConfig, load_config
from launch.training.build import make_engine, model_for_data, resolve_device, seed_everything
from launch.training.fit import make_optimizer
from launch.training.gpu import (
    StepTimer,
    autocast_context,
    prepare_device,
    prepare_model,
)
from parallel_backbones.distributed import available_cores
from parallel_backbones.engine import ModelLoss, ModelOutput, model_output


@dataclass
class Layout:
    """One benchmarked configuration."""

    name: str  # single | ddp | branch | hybrid
    world: int = 1
    threads: int = 1  # intra-op threads a rank
    micro_batches: int = 1
    dp: int = 1
    rows: tuple[tuple[int, ...], ...] | None = None  # branch rows placed by cost (None: by index)

    @property
    def label(self) -> str:
        if self.name == "single":
            return f"single process, {self.threads} thread{'s' if self.threads > 1 else ''}"
        if self.name == "ddp":
            return f"DDP x{self.world}"
        if self.name == "branch":
            how = f", by cost {[list(r) for r in self.rows]}" if self.rows else ""
            return f"branch-parallel x{self.world}, m={self.micro_batches}{how}"
        return f"hybrid {self.world // self.dp} branch ranks x dp {self.dp}, m={self.micro_batches}"


@dataclass
class BenchSpec:
    """What every benchmark process needs (picklable)."""

    cfg: RunConfig
    layout: Layout
    batch: int
    warmup: int
    steps: int  # timed steps a round
    repeats: int  # rounds (launch.benchmarks.rounds: every layout in turn)
    train: bool = True
    result: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def make_config(preset: str, overrides: list[str], quick: bool, device: str = "") -> RunConfig:
    """The benchmarked ``RunConfig``: ``preset`` + ``overrides`` (the ``tiny`` preset with ``quick``);
    ``device`` (cpu | cuda | cuda:N | auto; "" = the config's ``train.device``) sets ``train.device``.

    :raises RuntimeError: CUDA asked for where there is none."""
    device_override = [f"train.device={device}"] if device else []
    cfg = load_config("tiny" if quick else preset, list(overrides) + device_override)
    if cfg.train.device.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"--device {cfg.train.device}: no CUDA device is available here; use --device cpu")
    cfg.train.device = (
        "cpu" if cfg.train.device == "auto" and not torch.cuda.is_available() else cfg.train.device
    )
    return cfg


def synthetic_batch(cfg: Any, batch: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed batch in the dataset layout: images uint8 [B, N, 3, H, W], state [B, 3], target [B, 12, 2]."""
    g = torch.Generator().manual_seed(seed)
    n, s = len(cfg.model.raster_layers), cfg.raster.image_size
    return {
        "images": torch.randint(0, 256, (batch, n, 3, s, s), generator=g, dtype=torch.uint8),
        "state": torch.randn(batch, cfg.model.state_dim, generator=g),
        "target": torch.cumsum(torch.randn(batch, 12, 2, generator=g), dim=1),
    }


def device_of(cfg: RunConfig) -> torch.device:
    """The benchmarked config's ``train.device``."""
    return resolve_device(cfg.train.device)


def time_steps(
    step: Callable[[], None],
    warmup: int,
    steps: int,
    repeats: int,
    device: torch.device,
    barrier: Callable[[], None] | None = None,
) -> list[list[float]]:
    """Time of every step: ``repeats`` lists of ``steps`` seconds, after ``warmup`` untimed steps (CUDA
    events on a CUDA device, wall time of a synchronised step elsewhere: ``StepTimer``)."""
    timer = StepTimer(device)
    for _ in range(warmup):
        step()
    out = []
    for _ in range(repeats):
        if barrier is not None:
            barrier()
        times = []
        for _ in range(steps):
            times.append(timer.time(step))
        out.append(times)
    return out


def trace_steps(spec: BenchSpec, model: nn.Module, step: Callable[[], None], device: torch.device,
                barrier: Callable[[], None] | None) -> Path:
    """``spec.extra["trace_steps"]`` (default 3) more steps of ``step`` under ``launch.training.trace``,
    each started after ``barrier``; -> this rank's ``trace-rank{r}.json`` in ``spec.extra["trace"]``."""
    import torch.distributed as dist

    from launch.training.trace import Tracer

    tracer = Tracer(dist.get_rank() if barrier is not None else 0, device)
    with tracer.attached(model):
        for i in range(int(spec.extra.get("trace_steps", 3))):
            with tracer.step(i + 1, barrier):
                step()
    return tracer.write(Path(spec.extra["trace"]))


def trace_or_note(spec: BenchSpec, model: nn.Module, step: Callable[[], None], device: torch.device,
                   barrier: Callable[[], None] | None) -> None:
    """:func:`trace_steps`; a tracing failure costs only the trace (its reason in ``trace-error.txt``),
    never the timings already measured."""
    try:
        trace_steps(spec, model, step, device, barrier)
    except Exception as e:  # noqa: BLE001 - the benchmark's figures stand without the timeline
        folder = Path(spec.extra["trace"])
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "trace-error.txt").write_text(f"{type(e).__name__}: {e}\n")


class _WithHypotheses(nn.Module):
    """``forward`` returning ``forward_with_hypotheses`` so DDP sees the full training graph."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, state: torch.Tensor) -> Any:
        return self.model.forward_with_hypotheses(images, state)


def build_step(spec: BenchSpec, device: torch.device) -> tuple[Callable[[], None], nn.Module]:
    """``spec.layout`` built in this process (one rank of it where it has several; the caller sets the
    thread count): -> one step of it (training or inference) and the model it runs."""
    cfg, lay = spec.cfg, spec.layout
    data = synthetic_batch(cfg, spec.batch)
    prepare_device(cfg.gpu, device)
    seed_everything(cfg.train.seed)
    model = model_for_data(cfg, None)
    loss_fn = ModelLoss.of(model, cfg.loss)
    if lay.name in ("single", "ddp"):
        batch = {k: v.to(device) for k, v in data.items()}
        return _local_step(spec, model, loss_fn, batch, device), model
    return _fan_in_step(spec, model, loss_fn, data, device), model


def _local_step(spec: BenchSpec, model: nn.Module, loss_fn: ModelLoss, batch: dict[str, torch.Tensor],
                device: torch.device) -> Callable[[], None]:
    """One training (or inference) step of the single-process or DDP layout (this rank's share)."""
    import torch.distributed as dist

    cfg, lay = spec.cfg, spec.layout
    model = prepare_model(model.to(device), cfg.gpu, device)
    module: nn.Module = model
    if lay.name == "ddp":
        from torch.nn.parallel import DistributedDataParallel as DDP

        batch = {k: torch.tensor_split(v, lay.world)[dist.get_rank()] for k, v in batch.items()}
        module = DDP(_WithHypotheses(model), device_ids=[device.index] if device.type == "cuda" else None)
    opt = make_optimizer(model.named_parameters(), cfg.optim)

    def train_step() -> None:
        opt.zero_grad(set_to_none=True)
        with autocast_context(cfg.gpu, device):
            if lay.name == "ddp":
                out = ModelOutput(*module(batch["images"], batch["state"]))
            else:
                out = model_output(model, batch["images"], batch["state"])
            loss, _ = loss_fn(out, batch["target"])
        loss.backward()
        opt.step()

    def infer_step() -> None:
        with torch.no_grad(), autocast_context(cfg.gpu, device):
            model(batch["images"], batch["state"])

    if not spec.train:
        model.eval()
    return train_step if spec.train else infer_step


def _fan_in_step(spec: BenchSpec, model: nn.Module, loss_fn: ModelLoss, batch: dict[str, torch.Tensor],
                 device: torch.device) -> Callable[[], None]:
    """One training (or inference) step of this rank of the branch-parallel or hybrid layout."""
    import torch.distributed as dist

    from parallel_backbones.placement import Placement

    cfg, lay = spec.cfg, spec.layout
    placement = Placement.from_world(len(model.branches), lay.world, dp=lay.dp)
    if lay.rows is not None:  # placed by measured cost (bench train --placement index,auto)
        placement = dataclasses.replace(placement, rows=lay.rows)
    mesh = placement.build_mesh("cuda" if dist.get_backend() == "nccl" else "cpu")
    engine = make_engine(cfg, model, device, placement, mesh, micro_batches=lay.micro_batches)
    opt = make_optimizer(engine.named_parameters(), cfg.optim)
    col = {k: engine.column_shard(v) for k, v in batch.items()}

    def fan_in_step() -> None:
        opt.zero_grad(set_to_none=True)
        engine.train_step(col["images"], col["state"], col["target"], global_batch=spec.batch)
        opt.step()

    def fan_in_infer() -> None:
        with autocast_context(cfg.gpu, device):
            engine.infer(col["images"], col["state"])

    if not spec.train:
        engine.eval()
    return fan_in_step if spec.train else fan_in_infer


def summarize(times: list[list[float]], batch: int) -> dict[str, float]:
    """samples/s from the median step of each round (a repeat): median, min and max over rounds."""
    per_repeat = [batch / statistics.median(t) for t in times]
    return {
        "samples_per_s": statistics.median(per_repeat),
        "min": min(per_repeat),
        "max": max(per_repeat),
        "step_ms": 1000 * statistics.median(statistics.median(t) for t in times),
    }


def machine() -> dict[str, Any]:
    info = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cores": available_cores(),
        "torch": torch.__version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "load_avg": os.getloadavg()[0],
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(0)
        info["gpus"] = torch.cuda.device_count()
    return info


def write_json(obj: Any, path: Path) -> None:
    """``obj`` as indented JSON at ``path`` (atomically)."""
    atomic_write_json(path, obj, indent=2)


def add_device_arguments(parser: Any) -> None:
    """``--device`` and ``--skip-executors`` (shared by ``bench train`` and ``bench infer``)."""
    parser.add_argument(
        "--device",
        default="",
        help="cpu | cuda | cuda:N | auto (default: the config's train.device, auto = CUDA when available)",
    )
    parser.add_argument(
        "--skip-executors",
        action="store_true",
        help="do not compare the branch executors (sequential / streams / batched)",
    )


