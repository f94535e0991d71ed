"""How one process runs the model, as the ``[gpu]`` section (``launch.settings.GpuConfig``) says: the branch
executor, channels_last, bf16 autocast, ``torch.compile``; and event timing (``StepTimer``).

    model = prepare_model(model, cfg.gpu, device)       # executor, memory format, compile; in place
    with autocast_context(cfg.gpu, device):
        loss, terms = ModelLoss.of(model, cfg.loss)(model_output(model, images, state), target)

``channels_last = "auto"`` is a rule, not a timing (``resolve_channels_last``): ``on``, the layout cuDNN and
oneDNN run these MobileNetV2 backbones fastest in (measured on CPU by ``parallelnet bench memory-format``,
which also says what a GPU gives); the training command resolves it once per run and writes the answer
(``on`` / ``off``) into the run's config, so every rank, every resume and every rerun of the same command
uses the same format and trains the same numbers. ``autocast = "off"`` and ``compile = false`` by default.
See docs/gpu.md.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn

from launch.settings import GpuConfig
from parallel_backbones.model import ParallelNet

__all__ = ["GpuConfig", "use_channels_last", "resolve_channels_last", "channels_last_speedup",
           "prepare_model", "prepare_device", "autocast_context", "autocast_factory", "compile_mode",
           "StepTimer"]
CHANNELS_LAST_MIN_SPEEDUP = 1.05  # bench memory-format: a speed-up below this is noise, not a gain
AUTO_CHANNELS_LAST = "on"  # what gpu.channels_last=auto means (docs/gpu.md: why a rule, not a timing)
log = logging.getLogger("parallelnet.gpu")


def use_channels_last(gpu: GpuConfig, device: torch.device) -> bool:
    """Whether ``gpu.channels_last`` applies on ``device`` (an unresolved ``auto``: CUDA only)."""
    return gpu.channels_last == "on" or (gpu.channels_last == "auto" and device.type == "cuda")


def _backbone(model: nn.Module) -> nn.Module:
    """The convolutional part of any model of this project (a ParallelNet branch's, or the baseline's)."""
    if isinstance(model, ParallelNet):
        return model.branches[0].backbone
    inner = getattr(model, "mtp", None) or getattr(model, "covernet", None)
    if inner is None:
        raise TypeError(f"no MobileNetV2 backbone to time in {type(model).__name__}")
    return inner.backbone


def channels_last_speedup(model: nn.Module, device: torch.device, image_size: int, batch: int = 8,
                          repeats: int = 5) -> float:
    """Seconds of a forward + backward of ``model``'s backbone on a [batch, 3, image_size, image_size]
    batch in the contiguous format divided by the same in channels_last (median of ``repeats``,
    interleaved, after a warm-up). Runs on a copy: the model, its BatchNorm statistics and the global RNG
    are untouched."""
    probe = {fmt: copy.deepcopy(_backbone(model)).to(device).train() for fmt in ("contiguous", "cl")}
    probe["cl"] = probe["cl"].to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(0)
    x = torch.rand(batch, 3, image_size, image_size, generator=g).to(device)
    xs = {"contiguous": x, "cl": x.contiguous(memory_format=torch.channels_last)}
    timer = StepTimer(device)
    times: dict[str, list[float]] = {"contiguous": [], "cl": []}
    for i in range(repeats + 1):
        for fmt in times:
            t = timer.time(lambda f=fmt: probe[f](xs[f]).square().mean().backward())
            if i > 0:
                times[fmt].append(t)
    return statistics.median(times["contiguous"]) / statistics.median(times["cl"])


def resolve_channels_last(gpu: GpuConfig) -> str:
    """``gpu.channels_last`` as ``on`` / ``off``, written back into ``gpu`` (so a saved config records it):
    ``auto`` is ``on`` by rule (``AUTO_CHANNELS_LAST``), never by a timing, so that two runs of one command
    compute the same; ``on`` / ``off`` are kept."""
    if gpu.channels_last == "auto":
        gpu.channels_last = AUTO_CHANNELS_LAST
        log.info("gpu.channels_last=auto -> %s (the rule; `parallelnet bench memory-format` measures it)",
                 gpu.channels_last)
    return gpu.channels_last


def prepare_model(model: nn.Module, gpu: GpuConfig, device: torch.device, compiled: bool = True) -> nn.Module:
    """Apply ``gpu`` to ``model`` (already on ``device``) and return it: the memory format and
    (``compiled``) ``torch.compile`` (ParallelNet's branch executor is a constructor argument:
    ``build_model(..., branch_executor=gpu.branch_executor)``). The module keeps its type and state_dict keys:
    ParallelNet's ``forward_with_hypotheses`` is compiled on the instance (what one process calls), any
    other model with ``nn.Module.compile``. The branch-parallel runner calls neither: it compiles each
    rank's stages itself (``compile_mode``), so its ranks pass ``compiled=False``."""
    if use_channels_last(gpu, device):
        model = model.to(memory_format=torch.channels_last)
    if gpu.compile and compiled:
        mode = None if gpu.compile_mode == "default" else gpu.compile_mode
        if isinstance(model, ParallelNet):
            model.forward_with_hypotheses = torch.compile(  # type: ignore[method-assign]
                model.forward_with_hypotheses, mode=mode
            )
        else:
            model.compile(mode=mode)
    return model


def prepare_device(gpu: GpuConfig, device: torch.device) -> None:
    """Process-wide settings of ``gpu`` for ``device``: ``torch.backends.cudnn.benchmark`` on CUDA (cuDNN
    times its convolution algorithms once a shape and keeps the fastest; with it two runs of one command
    can differ in float rounding on a GPU, as cuDNN's backward kernels can anyway)."""
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = gpu.cudnn_benchmark


def autocast_factory(
    gpu: GpuConfig, device: torch.device
) -> Callable[[], contextlib.AbstractContextManager[Any]]:
    """A new :func:`autocast_context` each call (what the engines wrap around their training forwards)."""
    return lambda: autocast_context(gpu, device)


def compile_mode(gpu: GpuConfig) -> str | None:
    """``gpu.compile_mode`` when ``gpu.compile`` is on, else ``None`` (eager): what ``FanInEngine`` takes."""
    return gpu.compile_mode if gpu.compile else None


def autocast_context(gpu: GpuConfig, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """``torch.autocast(device.type, bfloat16)`` when ``gpu.autocast == "bf16"``, else a null context."""
    if gpu.autocast == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class StepTimer:
    """Seconds of one call: CUDA events on a CUDA device (GPU time of the work queued on the current
    stream, synchronised after), ``perf_counter`` around a synchronised call elsewhere."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.cuda = device.type == "cuda"

    @contextlib.contextmanager
    def _span(self) -> Iterator[list[float]]:
        box: list[float] = []
        if self.cuda:
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize(self.device)
            start.record()
            yield box
            end.record()
            end.synchronize()
            box.append(start.elapsed_time(end) / 1000.0)
        else:
            t0 = time.perf_counter()
            yield box
            box.append(time.perf_counter() - t0)

    def time(self, fn: Callable[[], Any]) -> float:
        with self._span() as box:
            fn()
        return box[0]
