"""Memory-format benchmark: what ``gpu.channels_last=auto`` measures, at several image sizes.

    parallelnet bench memory-format                         # the quick model, 64/112/300 px, this device
    parallelnet bench memory-format --config paper --sizes 300,500 --device cuda

For each size, ``launch.training.gpu.channels_last_speedup`` on the config's model (its MobileNetV2
backbone, one forward + backward at ``--batch``, the contiguous format and channels_last interleaved,
median of ``--repeats`` after a warm-up) and what a timing rule would choose (on at >=
``CHANNELS_LAST_MIN_SPEEDUP``); ``gpu.channels_last=auto`` itself is the rule ``on``, not this timing.
Writes ``<out>/memory_format.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default="quick", help="run config (preset or TOML) whose model to time")
    parser.add_argument("--sizes", default="64,112,300", help="comma-separated image sizes (pixels a side)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    parser.add_argument("--batch", type=int, default=8, help="batch of the timed forward + backward")
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per format (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (CPU)")


def run_memory_format_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Time both formats per size; returns (and writes) the result dict."""
    import torch
    from rich.console import Console
    from rich.table import Table

    from launch.benchmarks import BenchmarkError
    from launch.config import load_config
    from launch.training.gpu import CHANNELS_LAST_MIN_SPEEDUP, channels_last_speedup
    from parallel_backbones.model import build_model

    try:
        sizes = [int(s) for s in str(args.sizes).split(",") if s.strip()]
    except ValueError as err:
        raise BenchmarkError(f"--sizes {args.sizes!r} is not a comma-separated list of pixel sizes") from err
    if not sizes or min(sizes) < 32:
        raise BenchmarkError(f"--sizes {args.sizes!r}: give sizes of at least 32 px, e.g. 64,112,300")
    quick = bool(getattr(args, "quick", False))
    repeats = 1 if quick else args.repeats
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    model = build_model(load_config(args.config).model).to(device)
    rows = []
    for size in sizes:
        speedup = channels_last_speedup(model, device, size, batch=args.batch, repeats=repeats)
        rows.append({"image_size": size, "speedup": speedup,
                     "auto": "on" if speedup >= CHANNELS_LAST_MIN_SPEEDUP else "off"})
    result = {
        "benchmark": "memory_format",
        "config": args.config,
        "device": str(device),
        "batch": args.batch,
        "repeats": repeats,
        "threads": args.threads,
        "min_speedup": CHANNELS_LAST_MIN_SPEEDUP,
        "rows": rows,
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpus": os.cpu_count(), "loadavg": os.getloadavg(), "torch": torch.__version__},
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    table = Table(title=f"channels_last vs contiguous, {args.config} backbone fwd+bwd, batch {args.batch}, "
                        f"{device}, {args.threads} thread(s)")
    for col in ("image size", "speed-up", "auto chooses"):
        table.add_column(col)
    for r in rows:
        table.add_row(f"{r['image_size']} px", f"{r['speedup']:.2f}x", r["auto"])
    Console(stderr=True).print(table)
    out = Path(getattr(args, "out", None) or "report/bench")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "memory_format.json", result, indent=2)
    return result
