"""Building a raster cache (the layout is in ``data.cache``): ``build_cache`` renders a split's shards in
local worker processes and torchrun ranks, resumes an interrupted build and writes the manifest last."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from data.atomic import atomic_path, atomic_write_text
from data.cache.store import (
    CACHE_FORMAT,
    CacheError,
    ShardRecord,
    check_shard,
    plan_key,
    read_json,
    sha256_file,
    shard_name,
)
from data.raster import BASE_LAYERS, LayerRasterizer, RasterConfig

_WORKER_RASTERIZER: LayerRasterizer | None = None


def _init_worker(rasterizer: LayerRasterizer) -> None:
    import cv2

    cv2.setNumThreads(1)
    global _WORKER_RASTERIZER
    _WORKER_RASTERIZER = rasterizer


def _render_shard(args: tuple[str, int, list[str]]) -> tuple[int, dict[str, Any]]:
    out, shard_id, tokens = args
    assert _WORKER_RASTERIZER is not None
    return shard_id, write_shard(Path(out), shard_id, tokens, _WORKER_RASTERIZER)


_RENDER_BATCH = 16  # samples rendered per LayerRasterizer.base_stacks call


def write_shard(out: Path, shard_id: int, tokens: list[str], rasterizer: LayerRasterizer) -> dict[str, Any]:
    """Render ``tokens`` into ``out/shards/shard_<id>.npy`` (temporary name, then rename) and its sidecar."""
    shards = out / "shards"
    h, w = rasterizer.image_size
    name = shard_name(shard_id)
    final = shards / f"{name}.npy"
    with atomic_path(final, suffix=".npy.tmp") as tmp:
        arr = np.lib.format.open_memmap(
            tmp, mode="w+", dtype=np.uint8, shape=(len(tokens), len(BASE_LAYERS), h, w, 3)
        )
        for r in range(0, len(tokens), _RENDER_BATCH):
            pairs = [tuple(tok.split("_")) for tok in tokens[r : r + _RENDER_BATCH]]
            rasterizer.base_stacks(pairs, out=arr[r : r + len(pairs)])
        arr.flush()
        del arr
        info = {
            "file": final.name,
            "count": len(tokens),
            "bytes": tmp.stat().st_size,
            "sha256": sha256_file(tmp),
        }
    atomic_write_text(shards / f"{name}.json", json.dumps(info))
    return info


def _dist_rank() -> tuple[int, int]:
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def build_cache(
    out: str | Path,
    dataroot: str | Path,
    version: str,
    split: str,
    config: RasterConfig | None = None,
    *,
    workers: int = 1,
    shard_size: int = 64,
    rank: int | None = None,
    world_size: int | None = None,
    force: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Rasterize a split into ``out`` (see the module docstring). Resumes an interrupted build.

    :param workers: local processes rendering shards (each gets a pickled rasterizer, no devkit).
    :param rank, world_size: this process's share of the shards (default: torchrun's ``RANK``/``WORLD_SIZE``).
    :param force: delete whatever ``out`` holds and rebuild from scratch (else a cache made with other
        settings is refused and a matching one is resumed).
    :return: a summary with keys ``out, num_samples, num_shards, rendered, reused, complete, manifest``.
    :raises CacheError: ``out`` holds a cache made with other settings (and not ``force``).
    """
    from data.index import build_index

    out = Path(out)
    config = config if config is not None else RasterConfig()
    if rank is None or world_size is None:
        rank, world_size = _dist_rank()
    if not (0 <= rank < world_size):
        raise ValueError(f"rank {rank} is outside world size {world_size}")
    index = build_index(dataroot, version, split)
    tokens = index.tokens
    plan = _plan(dataroot, version, split, config, shard_size, tokens)
    _start(out, plan, index, rank, force)
    num_shards = plan["num_shards"]
    mine = [i for i in range(num_shards) if i % world_size == rank]
    todo, reused = _pending_shards(out, tokens, mine, shard_size, config.image_size)
    if todo:
        rasterizer = LayerRasterizer(dataroot, version, config)
        for m in sorted(set(index.map_names.tolist())):
            rasterizer.map_tables(m)  # prepare maps once here, not in every worker
        _run_shards(todo, rasterizer, workers, progress, len(tokens))
    complete = _finish_manifest(out, plan)
    return {
        "out": str(out),
        "num_samples": len(tokens),
        "num_shards": num_shards,
        "rendered": len(todo),
        "reused": reused,
        "complete": complete,
        "manifest": str(out / "manifest.json"),
    }


def _plan(dataroot: str | Path, version: str, split: str, config: RasterConfig, shard_size: int,
          tokens: list[str]) -> dict[str, Any]:
    """What a cache is made of (``plan.json``): the settings, the data's identity and the samples."""
    from data.nuscenes_io import dataroot_identity

    return {
        "format": CACHE_FORMAT,
        "config": config.to_dict(),
        "dataroot": str(Path(dataroot).resolve()),
        "dataroot_sha256": dataroot_identity(dataroot, version),
        "version": version,
        "split": split,
        "shard_size": shard_size,
        "num_shards": (len(tokens) + shard_size - 1) // shard_size,
        "layers": list(BASE_LAYERS),
        "image_size": list(config.image_size),
        "tokens": tokens,
    }


def _start(out: Path, plan: dict[str, Any], index: Any, rank: int, force: bool) -> None:
    """Refuse a folder holding another cache (unless ``force``: it is removed), then write the plan and the
    index (rank 0, or whoever finds no plan)."""
    import shutil

    plan_path = out / "plan.json"
    if force:
        if rank == 0 and (plan_path.exists() or (out / "manifest.json").exists()):
            shutil.rmtree(out)
    elif plan_path.is_file():
        old = read_json(plan_path, out, plan)
        if plan_key(old) != plan_key(plan):
            diffs = [k for k, v in plan_key(plan).items() if plan_key(old).get(k) != v]
            raise CacheError(
                f"{out} already holds a cache made with other settings (differs in: "
                f"{', '.join(diffs)}); pass --force to rebuild it, or choose another --out"
            )
    (out / "shards").mkdir(parents=True, exist_ok=True)
    if rank == 0 or not plan_path.is_file():
        atomic_write_text(plan_path, json.dumps(plan))
        if not (out / "index.npz").is_file():
            index.save(out / "index.npz")


def _pending_shards(out: Path, tokens: list[str], mine: list[int], shard_size: int,
                    image_size: tuple[int, int]) -> tuple[list[tuple[str, int, list[str]]], int]:
    """(shards of ``mine`` still to render, how many were complete and kept); a damaged one is redone."""
    h, w = image_size
    todo, reused = [], 0
    for i in mine:
        chunk = tokens[i * shard_size : (i + 1) * shard_size]
        side = out / "shards" / f"{shard_name(i)}.json"
        if side.is_file():
            try:
                info = json.loads(side.read_text())
                problem = check_shard(
                    out / "shards" / info["file"],
                    ShardRecord(start=i * shard_size, **info),
                    (len(chunk), len(BASE_LAYERS), h, w, 3),
                    full=True,
                )
            except (json.JSONDecodeError, TypeError, KeyError):
                problem = "bad sidecar"
            if problem is None and info["count"] == len(chunk):
                reused += 1
                continue
            side.unlink(missing_ok=True)
        todo.append((str(out), i, chunk))
    return todo, reused


def _run_shards(
    todo: list[tuple[str, int, list[str]]],
    rasterizer: LayerRasterizer,
    workers: int,
    progress: bool,
    total: int,
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    n_samples = sum(len(t[2]) for t in todo)
    columns = (TextColumn("rasterize"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("samples", total=n_samples)
        if workers <= 1 or len(todo) == 1:
            for out, i, chunk in todo:
                write_shard(Path(out), i, chunk, rasterizer)
                bar.advance(task, len(chunk))
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")  # workers receive a pickled rasterizer; they never hold the devkit
        with ctx.Pool(min(workers, len(todo)), initializer=_init_worker, initargs=(rasterizer,)) as pool:
            sizes = {i: len(chunk) for _, i, chunk in todo}
            for i, _info in pool.imap_unordered(_render_shard, todo):
                bar.advance(task, sizes[i])


def _finish_manifest(out: Path, plan: dict[str, Any]) -> bool:
    """Write ``manifest.json`` if every shard has its sidecar; return whether the cache is complete."""
    shards = []
    for i in range(plan["num_shards"]):
        side = out / "shards" / f"{shard_name(i)}.json"
        if not side.is_file():
            return False
        info = json.loads(side.read_text())
        shards.append(
            {
                "file": info["file"],
                "start": i * plan["shard_size"],
                "count": info["count"],
                "bytes": info["bytes"],
                "sha256": info["sha256"],
            }
        )
    manifest = {**plan, "counts": {"samples": len(plan["tokens"]), "shards": len(shards)}, "shards": shards}
    atomic_write_text(out / "manifest.json", json.dumps(manifest))
    return True
