"""Raster benchmark: our LayerRasterizer against the devkit's InputRepresentation, and loader throughput.

    parallelnet bench raster --dataroot worlds/mini --version v1.0-mini --split mini_train

1. One process, the same samples: the devkit's ``InputRepresentation(StaticLayerRasterizer,
   AgentBoxesWithFadedHistory, Rasterizer)`` against our five base layers, at the devkit's 500 px and at
   the paper's 300 px; samples/s and the speed-up. Ours renders the devkit's ``--devkit-samples`` samples
   (spread over the split), repeated up to ``--samples``, in batches of ``--raster-batch`` rendered into
   one reused buffer (``LayerRasterizer.base_stacks(out=...)``, as ``PredictionDataset`` and the cache
   writer do) and, reported beside, into new arrays (``base_layers_batch``) and one at a time
   (``base_layers``). Each is timed ``--repeats`` times (ours interleaved) and the fastest pass counts,
   for the devkit as for ours: a shared VM's speed drifts from minute to minute.
2. ``DataLoader`` over ``PredictionDataset`` (on-the-fly rasterizer, paper geometry, the paper's four
   branches) with 0, 1 and 2 workers: samples/s and each worker's peak RSS (and, on Linux, its private
   memory).

Every figure comes from real measurements or the benchmark fails saying why (``BenchmarkError``): a devkit
sample that raised is neither timed nor counted (its failure is recorded), a geometry where the devkit failed
on every sample stops the run, and the steady loader rate needs at least two batches.

Prints rich tables and writes JSON (``--json``, default ``<--out>/raster.json``).
"""

from __future__ import annotations

import argparse
import os
import resource
import time
from pathlib import Path
from typing import Any

import numpy as np

from data.atomic import atomic_write_json
from launch.benchmarks import BenchmarkError
from launch.benchmarks.raster_timing import MemoryProbe, spread_tokens, time_batches, time_calls

PAPER_BRANCHES = ["drivable+lane", "lane+agents", "drivable", "agents"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", required=True, help="nuScenes dataroot")
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument(
        "--split", default=None, help="challenge split (default: the version's training split)"
    )
    parser.add_argument("--devkit-samples", type=int, default=30, help="samples timed with the (slow) devkit")
    parser.add_argument(
        "--samples",
        type=int,
        default=300,
        help="calls timed with ours (the devkit's samples, repeated) and samples through the loader",
    )
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="DataLoader worker counts")
    parser.add_argument("--batch-size", type=int, default=16, help="DataLoader batch size")
    parser.add_argument(
        "--raster-batch",
        type=int,
        default=16,
        help="samples per LayerRasterizer.base_layers_batch call in the single-process part (also timed "
        "one at a time)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=3,
        help="timed passes of each variant (the devkit's too); the fastest counts, as with timeit",
    )
    parser.add_argument(
        "--json", type=Path, default=None, help="output JSON (default: <--out>/raster.json)"
    )
    parser.add_argument(
        "--engines",
        nargs="+",
        default=["direct", "canvas"],
        choices=["direct", "canvas", "canvas_all"],
        help="RasterConfig.engine values timed in the single-process part (the loader uses the first)",
    )


def _check_args(args: argparse.Namespace) -> None:
    """``--quick`` sizes, and ``BenchmarkError`` for counts that would measure nothing."""
    if getattr(args, "quick", False):  # a pass or two of everything (what the tests run)
        args.devkit_samples, args.samples = min(args.devkit_samples, 4), min(args.samples, 32)
        args.repeats = 1
        args.workers = [w for w in args.workers if w <= 1] or [0]
    for name in ("devkit_samples", "samples", "batch_size", "raster_batch", "repeats"):
        if getattr(args, name) < 1:
            raise BenchmarkError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.samples < 2 * args.batch_size:
        raise BenchmarkError(
            f"--samples {args.samples} gives the loader fewer than two batches of {args.batch_size}: its "
            f"steady rate (after the first batch) would not be measured; use --samples >= "
            f"{2 * args.batch_size}"
        )


def _devkit_representation(helper: Any, cfg: Any) -> Any:
    """The devkit's ``InputRepresentation`` at the geometry of ``cfg`` (a ``RasterConfig``)."""
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    view = {k: getattr(cfg, k) for k in ("resolution", "meters_ahead", "meters_behind", "meters_left",
                                          "meters_right")}
    static = StaticLayerRasterizer(helper, **view)
    agents = AgentBoxesWithFadedHistory(helper, seconds_of_history=cfg.seconds_of_history, **view)
    return InputRepresentation(static, agents, Rasterizer())


def _time_devkit(devkit: Any, tokens: list[str], repeats: int, preset: str) -> tuple[tuple, list, list[str]]:
    """The devkit's fastest pass (per timed sample) over ``tokens``; -> (wall s, CPU s, samples timed),
    every pass, the samples it failed on. ``BenchmarkError`` when it failed on all of them."""
    failures: list[str] = []
    time_calls(devkit.make_input_representation, tokens[:1], [])  # warm-up
    passes = []
    for _ in range(repeats):
        failures.clear()
        passes.append(time_calls(devkit.make_input_representation, tokens, failures))
    best = min(passes, key=lambda r: r[1] / max(r[2], 1))
    if best[2] == 0:
        raise BenchmarkError(
            f"the devkit failed on all {len(tokens)} samples at the {preset} geometry (first: "
            f"{failures[0] if failures else '?'}): nothing of it was timed; use other samples "
            "(--split, --devkit-samples)"
        )
    return best, passes, failures


def _time_ours(ours: Any, tokens: list[str], args: argparse.Namespace) -> dict[str, Any]:
    """Our rasterizer over ``tokens``: its first (preparing) pass, then the fastest of ``--repeats``
    interleaved passes one at a time, into new arrays and into a reused buffer, and the time by part."""
    t_prep = time.perf_counter()  # maps (and canvas tiles) prepared: a one-off per process, reported apart
    for tok in tokens:
        ours.base_layers(*tok.split("_"))
    t_prep = time.perf_counter() - t_prep
    runs: dict[str, list[tuple[float, float]]] = {"one": [], "new": [], "reuse": []}
    buf = np.zeros((args.raster_batch, 5, *ours.image_size, 3), np.uint8)  # allocated and touched
    for _ in range(args.repeats):  # interleaved, so a slow spell of the machine hits all three
        runs["one"].append(time_calls(ours.base_layers, tokens)[:2])
        runs["new"].append(time_batches(ours, tokens, args.raster_batch))
        runs["reuse"].append(time_batches(ours, tokens, args.raster_batch, buf=buf))
    best = {k: min(runs[k], key=lambda r: r[1]) for k in ("one", "new", "reuse")}
    parts: dict[str, float] = {}  # where the time goes: one more pass, timed layer by layer
    time_batches(ours, tokens, args.raster_batch, parts)
    return {"prep_s": t_prep, "runs": runs, "best": best, "parts": parts}


def _single_process_row(cfg: Any, engine: str, n_dev_tokens: int, dev: tuple, dev_passes: list,
                        failures: list[str], ours: Any, n_ours: int, m: dict[str, Any],
                        args: argparse.Namespace) -> dict[str, Any]:
    """One geometry and engine of the single-process part, as the JSON records it."""
    t_dev, c_dev, n_dev = dev
    (t_one, c_one), (t_new, c_new), (t_ours, c_ours) = (m["best"][k] for k in ("one", "new", "reuse"))
    dev_sps, our_sps = n_dev / t_dev, n_ours / t_ours
    return {
        "engine": engine,
        "image_size": list(cfg.image_size),
        "devkit_samples": n_dev_tokens,
        "devkit_samples_timed": n_dev,
        "ours_samples": n_ours,
        "devkit_samples_per_s": dev_sps,
        "ours_samples_per_s": our_sps,
        "speedup": our_sps / dev_sps,
        # per core: samples per CPU-second of the process (robust to other load on a shared machine)
        "devkit_samples_per_cpu_s": n_dev / c_dev,
        "ours_samples_per_cpu_s": n_ours / c_ours,
        "speedup_cpu": (n_ours / c_ours) / (n_dev / c_dev),
        "ours_batch": args.raster_batch,
        "repeats": args.repeats,
        "devkit_cpu_s_per_repeat": [c for _, c, _ in dev_passes],
        "ours_cpu_s_per_repeat": {k: [c for _, c in v] for k, v in m["runs"].items()},
        "ours_new_arrays_samples_per_s": n_ours / t_new,
        "ours_new_arrays_samples_per_cpu_s": n_ours / c_new,
        "ours_one_at_a_time_samples_per_s": n_ours / t_one,
        "ours_one_at_a_time_samples_per_cpu_s": n_ours / c_one,
        "ours_ms_per_sample": 1000 * t_ours / n_ours,
        "devkit_ms_per_sample": 1000 * t_dev / n_dev,
        "ms_per_part": {k: 1000 * v / n_ours for k, v in m["parts"].items()},
        "first_pass_s": m["prep_s"],
        "canvas_mb": ours.canvas_bytes / 2**20,
        "devkit_failures": failures,
    }


def _single_process(args: argparse.Namespace, helper: Any, tokens: list[str], table: Any,
                    engines: list[str]) -> dict[str, Any]:
    """Part 1: the devkit against ours on the same samples, at the devkit's and the paper's geometry."""
    from data.raster import LayerRasterizer, RasterConfig

    out: dict[str, Any] = {}
    for preset in ("devkit", "paper"):
        cfg = RasterConfig.preset(preset, engine=engines[0])
        # the same samples for both: ours renders the devkit's samples, repeated up to --samples calls
        dev_tokens = spread_tokens(tokens, args.devkit_samples)
        repeats = -(-args.samples // len(dev_tokens))
        our_tokens = (dev_tokens * repeats)[: max(args.samples, len(dev_tokens))]
        dev, dev_passes, failures = _time_devkit(_devkit_representation(helper, cfg), dev_tokens,
                                                 args.repeats, preset)
        for engine in engines:
            ours = LayerRasterizer(
                args.dataroot, args.version, RasterConfig.preset(preset, engine=engine), annotations=table
            )
            m = _time_ours(ours, our_tokens, args)
            key = preset if engine == engines[0] else f"{preset}/{engine}"
            out[key] = _single_process_row(cfg, engine, len(dev_tokens), dev, dev_passes, failures, ours,
                                           len(our_tokens), m, args)
    return out


def _loader_pass(dataset: Any, workers: int, batch_size: int) -> dict[str, Any]:
    """One pass of a ``DataLoader`` with ``workers`` over ``dataset`` (a ``MemoryProbe``)."""
    from torch.utils.data import DataLoader

    loader = DataLoader(dataset, batch_size=batch_size, num_workers=workers, shuffle=False,
                        persistent_workers=False, multiprocessing_context="spawn" if workers > 0 else None)
    peaks: dict[int, tuple[int, int]] = {}
    n = n_first = 0
    t0 = time.perf_counter()
    t_first = None
    for batch in loader:
        if t_first is None:
            t_first = time.perf_counter()
            n_first = len(batch["_pid"])
        n += len(batch["_pid"])
        for pid, rss, priv in zip(batch["_pid"].tolist(), batch["_maxrss_kb"].tolist(),
                                  batch["_private_kb"].tolist(), strict=True):
            old = peaks.get(pid, (0, 0))
            peaks[pid] = (max(old[0], rss), max(old[1], priv))
    t_end = time.perf_counter()
    if t_first is None or n <= n_first:
        raise BenchmarkError(
            f"the loader with {workers} workers gave {n} samples in at most one batch: its steady rate "
            "was not measured; use more --samples"
        )
    return {
        "workers": workers,
        "samples": n,
        "samples_per_s": n / (t_end - t0),
        "steady_samples_per_s": (n - n_first) / (t_end - t_first),
        "startup_s": (t_first or t_end) - t0,
        "worker_peak_rss_mb": [v[0] / 1024 for v in peaks.values()] if workers else [],
        "worker_private_mb": [v[1] / 1024 for v in peaks.values()] if workers else [],
        "main_peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_raster_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Run both parts (see the module docstring) and return the measurements as a dict.

    :raises BenchmarkError: a count that measures nothing, or a figure that could not be measured."""
    import cv2
    import torch

    from data.dataset import PredictionDataset
    from data.index import build_index
    from data.nuscenes_io import default_splits, open_nuscenes, split_tokens
    from data.raster import AnnotationTable, LayerRasterizer, RasterConfig

    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    _check_args(args)
    split = args.split or default_splits(args.version)[0]
    nusc, helper = open_nuscenes(args.dataroot, args.version)
    tokens = split_tokens(split, args.dataroot)
    table = AnnotationTable.from_nuscenes(nusc)
    engines = list(getattr(args, "engines", None) or ["direct"])
    result: dict[str, Any] = {
        "dataroot": str(args.dataroot),
        "version": args.version,
        "split": split,
        "machine": f"{os.cpu_count()} CPU cores visible",
        "single_process": _single_process(args, helper, tokens, table, engines),
        "loader": [],
    }
    index = build_index(args.dataroot, args.version, split)
    index = index.subset(np.arange(min(args.samples, len(index))))
    ours = LayerRasterizer(
        args.dataroot, args.version, RasterConfig.preset("paper", engine=engines[0]), annotations=table
    )
    for m in sorted(set(index.map_names.tolist())):
        ours.map_tables(m)
    dataset = MemoryProbe(PredictionDataset(index, PAPER_BRANCHES, rasterizer=ours))
    result["loader"] = [_loader_pass(dataset, workers, args.batch_size) for workers in args.workers]
    return result


def _single_process_table(result: dict[str, Any]) -> Any:
    from rich.table import Table

    batch = next((m.get("ours_batch") for m in result["single_process"].values()), None)
    t = Table(
        title=f"rasterization, one process ({result['machine']}; {result['split']}; "
        f"ours in batches of {batch} into a reused buffer)"
    )
    for c in ("geometry", "devkit samples/s", "ours samples/s", "ours ms/sample", "speed-up", "devkit /CPU-s",
              "ours /CPU-s", "speed-up (CPU)", "ours into new arrays /CPU-s", "ours 1 at a time /CPU-s"):
        t.add_column(c, justify="right")
    for preset, m in result["single_process"].items():
        h, w = m["image_size"]
        t.add_row(
            f"{preset} {h}x{w} ({m.get('engine', 'direct')})",
            f"{m['devkit_samples_per_s']:.2f}",
            f"{m['ours_samples_per_s']:.0f}",
            f"{m['ours_ms_per_sample']:.2f}",
            f"{m['speedup']:.0f}x",
            f"{m['devkit_samples_per_cpu_s']:.2f}",
            f"{m['ours_samples_per_cpu_s']:.0f}",
            f"{m['speedup_cpu']:.0f}x",
            f"{m['ours_new_arrays_samples_per_cpu_s']:.0f}"
            if "ours_new_arrays_samples_per_cpu_s" in m
            else "-",
            f"{m['ours_one_at_a_time_samples_per_cpu_s']:.0f}" if "ours_batch" in m else "-",
        )
    return t


def _parts_table(result: dict[str, Any]) -> Any:
    from rich.table import Table

    parts = Table(title="where our time goes (CPU ms a sample, each part timed in a separate pass)")
    names = sorted({k for m in result["single_process"].values() for k in m.get("ms_per_part", {})})
    parts.add_column("geometry (engine)")
    for n in names:
        parts.add_column(n, justify="right")
    for preset, m in result["single_process"].items():
        h, w = m["image_size"]
        p = m.get("ms_per_part", {})
        parts.add_row(f"{preset} {h}x{w} ({m['engine']})", *(f"{p[n]:.2f}" if n in p else "-" for n in names))
    return parts


def _loader_table(result: dict[str, Any]) -> Any:
    from rich.table import Table

    t = Table(title="DataLoader over PredictionDataset (rasterizer on the fly, paper 300x300, 4 branches)")
    for c in ("workers", "samples/s", "steady samples/s", "start-up s", "worker peak RSS MB",
              "worker private MB"):
        t.add_column(c, justify="right")
    for m in result["loader"]:
        t.add_row(
            str(m["workers"]),
            f"{m['samples_per_s']:.0f}",
            f"{m['steady_samples_per_s']:.0f}",
            f"{m['startup_s']:.1f}",
            ", ".join(f"{v:.0f}" for v in m["worker_peak_rss_mb"]) or "-",
            ", ".join(f"{v:.0f}" for v in m["worker_private_mb"]) or "-",
        )
    return t


def print_raster_benchmark(result: dict[str, Any]) -> None:
    """The three tables of a ``run_raster_benchmark`` result."""
    from rich.console import Console

    console = Console()
    for table in (_single_process_table(result), _parts_table(result), _loader_table(result)):
        console.print(table)


def run_raster_command(args: argparse.Namespace) -> dict[str, Any]:
    """``parallelnet bench raster``: run, print the tables, write the JSON (atomically); the result."""
    result = run_raster_benchmark(args)
    print_raster_benchmark(result)
    path = args.json or Path(getattr(args, "out", None) or "report/bench") / "raster.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, result, indent=2)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    import sys

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="report/bench", help="folder for raster.json")
    add_arguments(p)
    try:
        run_raster_command(p.parse_args())
    except BenchmarkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(1)
