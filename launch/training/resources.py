"""Resources before ranks: what ``--nproc N`` needs of this machine, checked before any rank starts.

A rank's memory is estimated as ``BASE_MB`` (the interpreter, torch and the project, measured) plus its
model state (weights, gradients and two Adam moments of every parameter: 16 bytes each) plus its
activations (``ACTIVATION_BYTES`` per input pixel of a sample's branch image, measured, times the rank's
share of a batch). The constants and the commands that measured them are in docs/training.md ("Resources
before ranks").
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from launch.training import TrainError
from parallel_backbones.distributed import available_cores

if TYPE_CHECKING:  # pragma: no cover
    from rich.console import Console

    from launch.config import RunConfig

BASE_MB = 330.0  # RSS of a rank before its model and data (python, torch, the project)
ACTIVATION_BYTES = 60.0  # bytes kept for backward per input pixel (3 channels x H x W) of a branch image


def rank_memory_mb(cfg: RunConfig, nproc: int) -> float:
    """Estimated peak memory (MB) of one of ``nproc`` ranks training ``cfg`` (see the module docstring)."""
    from parallel_backbones.model import build_model

    branches = len(cfg.model.branch_layers)
    per_rank = max(1, -(-branches // nproc))  # branches on the busiest rank
    params = sum(p.numel() for p in build_model(cfg.model).parameters())
    state_mb = 16 * params * min(1.0, per_rank / branches + 0.1) / 2**20
    dp = max(1, nproc // branches)
    pixels = 3 * cfg.raster.image_size**2 * per_rank * -(-cfg.train.batch_size // dp)
    return BASE_MB + state_mb + ACTIVATION_BYTES * pixels / 2**20


def available_memory_mb() -> float | None:
    """``MemAvailable`` of ``/proc/meminfo`` in MB (``None`` where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_resources(cfg: RunConfig, nproc: int, console: Console | None) -> None:
    """Warn (on ``console``) when ``nproc`` ranks outnumber the cores; refuse (``TrainError`` naming the
    fix) a job whose estimated memory exceeds what is available, before any rank starts. GPU ranks hold
    their activations on the GPU: only the base is counted for them."""
    cores = available_cores()
    if nproc > cores and console is not None:
        console.print(f"warning: --nproc {nproc} ranks on {cores} cores take turns on them (each step "
                      f"about {nproc / cores:.0f}x slower than with one core a rank); give --nproc "
                      f"{cores} or fewer for speed", highlight=False)
    available = available_memory_mb()
    if available is None or cfg.train.device.startswith("cuda"):
        return
    need = rank_memory_mb(cfg, nproc)
    if nproc * need > available:
        fits = int(available // need)
        raise TrainError(
            f"--nproc {nproc}: a rank of this config needs about {need:.0f} MB, {nproc} ranks about "
            f"{nproc * need / 1024:.1f} GB, but {available / 1024:.1f} GB is available; give --nproc "
            f"{max(1, fits)} or fewer, or lower train.batch_size / raster.image_size (docs/training.md, "
            "Resources before ranks)")
