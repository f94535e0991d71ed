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

BASE_MB = 430.0  # a rank before its model and data (python, torch, the project), proportional set size
ACTIVATION_BYTES = 150.0  # bytes kept for backward per input pixel (3 channels x H x W) of a branch image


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


def measure_ranks(train_args: list[str], poll_s: float = 0.05) -> list[tuple[float, float]]:
    """Run ``parallelnet train TRAIN_ARGS`` (``--nproc N`` among them) and -> (peak resident memory, peak
    proportional set size: shared pages split between their holders), MB, of each rank, read from
    ``/proc`` while they run: ``python -m launch.training.resources TRAIN_ARGS`` (docs/training.md)."""
    import subprocess
    import sys
    import time

    proc = subprocess.Popen([sys.executable, "-m", "launch.cli", "train", *train_args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    peaks: dict[int, tuple[float, float]] = {}
    while proc.poll() is None:
        for pid in _ranks(proc.pid):
            try:
                rss = _kb(Path(f"/proc/{pid}/status"), "VmHWM:")
                pss = _kb(Path(f"/proc/{pid}/smaps_rollup"), "Pss:")
            except OSError:
                continue
            old = peaks.get(pid, (0.0, 0.0))
            peaks[pid] = (max(old[0], rss / 1024), max(old[1], pss / 1024))
        time.sleep(poll_s)
    return sorted(peaks.values(), reverse=True)


def _kb(path: Path, key: str) -> int:
    for line in path.read_text().splitlines():
        if line.startswith(key):
            return int(line.split()[1])
    return 0


def _ranks(launcher: int) -> list[int]:
    """The ranks under ``launcher``: its children's children (forked by the forkserver), else its children."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            ppid = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(stat.parent.name))
    direct = children.get(launcher, [])
    forked = [g for c in direct for g in children.get(c, [])]
    return forked or direct


if __name__ == "__main__":  # python -m launch.training.resources <parallelnet train arguments>
    import sys

    for rss, pss in measure_ranks(sys.argv[1:]):
        print(f"rank: peak RSS {rss:.0f} MB, peak PSS {pss:.0f} MB")
