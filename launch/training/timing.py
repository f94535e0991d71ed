"""Model-forward latency at a fixed batch, in any layout (rasterization and data loading excluded).

    timing = time_inference(engine, dataset, batch_size=100)   # the paper: 5.4 ms a scene on a V100

The batch is ``batch_size`` real samples of the dataset (repeated if it is smaller), already on the
engine's device; every repeat is ``engine.predict`` between two ``engine.synchronize()`` calls (CUDA work
finished, every rank arrived), so one layout's figure is the time of the whole job's forward.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass

import torch
from torch.utils.data import Dataset

from parallel_backbones.engine import Engine


@dataclass
class InferenceTiming:
    """Model-forward latency at a fixed batch (rasterization and data loading excluded)."""

    batch_size: int
    ms_per_batch: float
    ms_per_scene: float
    repeats: int
    threads: int
    device: str
    spread_ms_per_scene: tuple[float, float] = (math.nan, math.nan)


def time_inference(
    engine: Engine,
    dataset: Dataset,
    batch_size: int = 100,
    repeats: int = 5,
    warmup: int = 1,
    device_label: str | None = None,
) -> InferenceTiming | None:
    """Median ``engine.predict`` time of one batch of ``batch_size`` samples over ``repeats`` (after
    ``warmup``), reported per scene as the paper does. Collective; the timing on the writer, ``None``
    elsewhere. ``device_label`` describes the layout (default: the engine's device)."""
    n = len(dataset)
    items = [dataset[i % n] for i in engine.shard(range(batch_size))]
    images = torch.stack([it["images"] for it in items]).to(engine.device)
    state = torch.stack([it["state"] for it in items]).to(engine.device)
    engine.eval()
    times = []
    with torch.no_grad():
        for r in range(warmup + repeats):
            engine.synchronize()
            t0 = time.perf_counter()
            engine.predict(images, state)
            engine.synchronize()
            if r >= warmup:
                times.append(time.perf_counter() - t0)
    if not engine.is_writer:
        return None
    ms = 1000.0 * statistics.median(times)
    return InferenceTiming(
        batch_size=batch_size,
        ms_per_batch=ms,
        ms_per_scene=ms / batch_size,
        repeats=repeats,
        threads=torch.get_num_threads(),
        device=device_label or str(engine.device),
        spread_ms_per_scene=(1000.0 * min(times) / batch_size, 1000.0 * max(times) / batch_size),
    )
