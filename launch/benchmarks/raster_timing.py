"""The raster benchmark's measuring tools: timed calls and batches of a rasterizer (wall and CPU seconds),
and ``MemoryProbe``, a dataset wrapper whose items report their process's peak and private memory."""

from __future__ import annotations

import os
import resource
import time
from typing import Any

import numpy as np


def _peak_rss_kb() -> int:
    """Peak resident memory of this process in KiB: ``VmHWM`` (reset at exec, unlike ``ru_maxrss``, which a
    spawned worker inherits from its parent)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _private_kb() -> int:
    """Private (unshared) resident memory of this process in KiB (Linux), 0 where unknown."""
    try:
        total = 0
        with open("/proc/self/smaps_rollup") as fh:
            for line in fh:
                if line.startswith(("Private_Clean:", "Private_Dirty:")):
                    total += int(line.split()[1])
        return total
    except OSError:
        return 0


class MemoryProbe:
    """Wraps a dataset: each item also reports its process id, peak RSS and private memory (KiB).

    /proc is read at most every ``every`` items per process (reading smaps costs milliseconds)."""

    def __init__(self, dataset: Any, every: int = 16) -> None:
        self.dataset = dataset
        self.every = every
        self._count = 0
        self._last = (0, 0)

    def __len__(self) -> int:
        return len(self.dataset)

    def __getstate__(self) -> dict[str, Any]:
        # a worker starts its own count: never report the parent's memory from a pickled reading
        return {**self.__dict__, "_count": 0, "_last": (0, 0)}

    def _tag(self, item: dict[str, Any]) -> dict[str, Any]:
        if self._count % self.every == 0 or self._count + 1 == len(self.dataset):
            self._last = (_peak_rss_kb(), _private_kb())
        self._count += 1
        item["_pid"] = os.getpid()
        item["_maxrss_kb"], item["_private_kb"] = self._last
        return item

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self._tag(self.dataset[i])

    def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
        # the DataLoader's batched fetch, as for the dataset itself (images rendered as one batch)
        return [self._tag(item) for item in self.dataset.__getitems__(indices)]


def time_calls(
    fn: Any, tokens: list[str], failures: list[str] | None = None
) -> tuple[float, float, int]:
    """(wall seconds, CPU seconds of this process, calls timed) to call ``fn(instance, sample)`` on every
    token.

    With ``failures`` given, the devkit's own known crash (``get_map_mask`` AttributeError on a polygon that
    only touches the patch edge) is recorded there instead of aborting, and that call is neither timed nor
    counted: the times and the count are those of the calls that rendered a sample."""
    if failures is None:
        t0, c0 = time.perf_counter(), time.process_time()
        for tok in tokens:
            fn(*tok.split("_"))
        return time.perf_counter() - t0, time.process_time() - c0, len(tokens)
    wall = cpu = 0.0
    done = 0
    for tok in tokens:
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            fn(*tok.split("_"))
        except AttributeError as exc:
            failures.append(f"{tok}: {exc}")
            continue
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        done += 1
    return wall, cpu, done


def time_batches(
    rasterizer: Any,
    tokens: list[str],
    batch: int,
    timings: dict[str, float] | None = None,
    buf: np.ndarray | None = None,
) -> tuple[float, float]:
    """(wall seconds, CPU seconds) to render ``tokens`` ``batch`` at a time: into ``buf``, one reused
    [batch, 5, H, W, 3] buffer (``base_stacks(out=...)``, what the dataset and the cache writer do), or
    without ``buf`` into new arrays (``base_layers_batch``, which also fills ``timings`` per part).

    The caller allocates ``buf`` once and touches it before timing: a loader reuses its buffer for the
    whole run, so mapping its pages (page faults and, on Linux, the compaction of transparent huge pages
    that the first touch of a large NumPy array can cost) is a one-off, not a per-sample cost."""
    if buf is not None and timings is not None:
        raise ValueError("per-part timings come from base_layers_batch: pass no buffer")
    pairs = [(tok.split("_")[0], tok.split("_")[1]) for tok in tokens]
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(0, len(pairs), batch):
        chunk = pairs[i : i + batch]
        if buf is not None:
            rasterizer.base_stacks(chunk, out=buf[: len(chunk)])
        else:
            rasterizer.base_layers_batch(chunk, timings)
    return time.perf_counter() - t0, time.process_time() - c0


def spread_tokens(tokens: list[str], n: int) -> list[str]:
    if n >= len(tokens):
        return list(tokens)
    step = len(tokens) / n
    return [tokens[int(i * step)] for i in range(n)]
