"""Rasterize a split's five base layers into a memory-mapped cache, check a cache, or measure parity.

Examples::

    parallelnet rasterize --config quick --dataroot worlds/small --cache cache/quick   # what
    parallelnet train --config quick --dataroot worlds/small --set data.cache=cache/quick  # reads
    parallelnet rasterize --dataroot worlds/mini --version v1.0-mini --split mini_train --out cache/mini_train
    parallelnet rasterize --dataroot worlds/mini --version v1.0-mini --split mini_val --out C --image-size 64
    parallelnet rasterize --dataroot worlds/mini --version v1.0-mini --split mini_train --out C --workers 2
    torchrun --nproc-per-node 2 -m launch.cli rasterize ... --out C       # shards split across ranks
    parallelnet rasterize --out C --verify                                # every shard's sha256
    parallelnet rasterize --dataroot worlds/mini --version v1.0-mini --split mini_train --parity 200

The geometry is the run config's (``--config``, with ``--set`` overrides: its ``raster`` section, the same
settings ``parallelnet train`` uses, so the cache serves that config at any ``raster.image_size``), else a
preset (``paper`` for a cache, ``devkit`` for ``--parity``); ``--image-size``, ``--seconds-of-history`` and
``--engine`` change it. ``--out`` is one split's cache folder; ``--cache ROOT`` writes ``ROOT/<split>`` for
each split (default with ``--config``: its training and validation splits), the layout ``data.cache`` reads.

The cache resumes: rerunning the same command renders only shards that are missing or damaged. A folder made
with other settings or from another dataroot is refused unless ``--force``.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_json
from data.raster import (
    LANE_HUE_GOAL_DEG,
    PARITY_GOALS,
    RASTER_ENGINES,
    RASTER_PRESETS,
    RasterConfig,
    parity_problems,
)
from launch.commands.options import add_set_option
from launch.console import fail, stderr, stdout


class UsageError(ValueError):
    """Flags that do not go together (exit code 2)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--dataroot",
        default=None,
        help="nuScenes dataroot (real nuScenes or an embedded world); default: the --config's data.dataroot",
    )
    parser.add_argument(
        "--version",
        default=None,
        help="dataset version folder, e.g. v1.0-trainval; default: the --config's data.version, else "
        "v1.0-mini",
    )
    parser.add_argument(
        "--split",
        action="append",
        default=None,
        help="prediction challenge split (repeatable with --cache); default: the version's training split "
        "(with --cache: the --config's, or the version's, training and validation splits)",
    )
    parser.add_argument("--out", type=Path, default=None, help="the cache folder of one split")
    parser.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="a cache root, the folder data.cache names: writes <cache>/<split> for each split",
    )
    parser.add_argument(
        "--config",
        default=None,
        help="run config (preset name or TOML) whose raster settings, dataroot, version and splits to use",
    )
    add_set_option(parser, "override a field of --config, e.g. --set raster.image_size=112 (repeatable)")
    parser.add_argument(
        "--preset",
        choices=sorted(RASTER_PRESETS),
        default=None,
        help="raster geometry without --config: devkit = 500 px at 0.1 m/px, paper = 300 px over the same "
        "view (None = paper for a cache, devkit for --parity)",
    )
    parser.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="pixels a side over the same field of view (e.g. 64 for the quick config); overrides the "
        "preset's or the config's",
    )
    parser.add_argument(
        "--seconds-of-history",
        type=float,
        default=None,
        help="seconds of agent history drawn faded; None = the preset's or config's (0 = current moment)",
    )
    parser.add_argument(
        "--engine",
        choices=list(RASTER_ENGINES),
        default=None,
        help="map-layer engine: direct (default; per-sample drawing, meets the parity goals) or canvas "
        "(per-map pre-rendered tiles, faster, approximate; see docs/data.md)",
    )
    parser.add_argument("--workers", type=int, default=1, help="local rendering processes")
    parser.add_argument("--shard-size", type=int, default=64, help="samples per shard file")
    parser.add_argument("--force", action="store_true", help="delete what the folder holds and rebuild")
    parser.add_argument(
        "--verify",
        action="store_true",
        help="check a finished cache instead of building: every shard's size, header and sha256 (and, where "
        "given, that it matches the geometry, dataroot, version and split)",
    )
    parser.add_argument(
        "--parity",
        type=int,
        nargs="?",
        const=200,
        default=None,
        metavar="N",
        help="compare N samples (200 if no N) with the devkit's own rendering and report IoU",
    )
    parser.add_argument(
        "--tokens",
        nargs="+",
        default=None,
        metavar="INSTANCE_SAMPLE",
        help="with --parity: compare exactly these samples (e.g. one the devkit failed on)",
    )
    parser.add_argument("--parity-json", type=Path, default=None, help="write the parity report here")
    parser.add_argument(
        "--index-only",
        action="store_true",
        help="write only the split's sample index (<folder>/index.npz), no images",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


@dataclasses.dataclass
class RasterizeJob:
    """What the flags resolve to."""

    dataroot: str | None
    version: str
    splits: list[str]
    config: RasterConfig
    geometry_given: bool  # the geometry came from a flag (checked by --verify), not a default


def resolve_job(args: argparse.Namespace) -> RasterizeJob:
    """Raster config, dataroot, version and splits from the flags (``UsageError`` / ``ConfigError``)."""
    from data.nuscenes_io import default_splits

    if args.out is not None and args.cache is not None:
        raise UsageError("give --out (one split's folder) or --cache (a root of <split> folders), not both")
    if args.overrides and args.config is None:
        raise UsageError("--set overrides a --config; give --config too (e.g. --config quick)")
    if args.config is not None and args.preset is not None:
        raise UsageError("--config sets the geometry; drop --preset (or use --image-size to change it)")
    for_parity = args.parity is not None
    if args.config is not None:
        from launch.config import load_config

        run = load_config(args.config, args.overrides)
        config = run.raster.to_raster_config()
        dataroot = args.dataroot or run.data.dataroot
        version = args.version or run.data.version
        tr, va = default_splits(version)
        default = [run.data.train_split or tr, run.data.val_split or va]
    else:
        config = RasterConfig.preset(args.preset or ("devkit" if for_parity else "paper"))
        dataroot = args.dataroot
        version = args.version or "v1.0-mini"
        default = list(default_splits(version))
    if args.image_size is not None:
        if args.image_size < 1:
            raise UsageError(f"--image-size must be a positive number of pixels, got {args.image_size}")
        config = dataclasses.replace(
            config, resolution=(config.meters_ahead + config.meters_behind) / args.image_size
        )
        if config.image_size[0] != args.image_size:
            raise UsageError(
                f"--image-size {args.image_size} gives {config.image_size[0]} rows over this field of view; "
                "choose a size that divides it"
            )
    changes: dict[str, Any] = {}
    if args.seconds_of_history is not None:
        changes["seconds_of_history"] = args.seconds_of_history
    if args.engine is not None:
        changes["engine"] = args.engine
    config = dataclasses.replace(config, **changes)
    if args.split:
        splits = list(dict.fromkeys(args.split))
    elif args.cache is not None and not for_parity:
        splits = default
    else:
        splits = default[:1]
    if len(splits) > 1 and (args.out is not None or for_parity):
        raise UsageError(
            f"{'--parity' if for_parity else '--out'} takes one split, got {', '.join(splits)}; use --cache "
            "ROOT for several"
        )
    given = any(
        v is not None
        for v in (args.config, args.preset, args.image_size, args.seconds_of_history, args.engine)
    )
    return RasterizeJob(dataroot, version, splits, config, given)


def _fmt(x: float | None, spec: str, scale: float = 1.0, suffix: str = "") -> str:
    return "not measured" if x is None else f"{scale * x:{spec}}{suffix}"


def _parity_tokens(args: argparse.Namespace, job: RasterizeJob) -> list[str]:
    """``--tokens``, else ``--parity`` samples spread over the split (deterministically)."""
    from data.nuscenes_io import split_tokens

    if args.tokens:
        tokens = list(args.tokens)
        bad = [t for t in tokens if t.count("_") != 1]
        if bad:
            raise UsageError(f"--tokens takes <instance>_<sample> tokens, got {bad[0]!r}")
        return tokens
    tokens = split_tokens(job.splits[0], job.dataroot)
    n = min(args.parity, len(tokens))
    if n < len(tokens):  # spread over the split, deterministically
        step = len(tokens) / n
        tokens = [tokens[int(i * step)] for i in range(n)]
    return tokens


def _parity_table(report: dict[str, Any], split: str, config: RasterConfig) -> Any:
    from rich.table import Table

    table = Table(
        title=f"parity with nuscenes-devkit ({report['samples']} samples of {split}, "
        f"{config.image_size[0]}x{config.image_size[1]} px, {config.resolution:g} m/px)"
    )
    for col in ("layer", "IoU", "goal", "worst sample IoU", "identical pixels", "hue diff (deg)"):
        table.add_column(col, justify="right" if col != "layer" else "left")
    for name, m in report["layers"].items():
        table.add_row(
            name,
            _fmt(m["iou"], ".4f"),
            f">= {PARITY_GOALS[name]:.2f}",
            _fmt(m["worst_sample_iou"], ".4f"),
            _fmt(m["identical_pixels"], ".3f", 100, "%"),
            _fmt(m["mean_hue_diff_deg"], ".2f", suffix=f" (<= {LANE_HUE_GOAL_DEG:g})")
            if "mean_hue_diff_deg" in m
            else "",
        )
    return table


def run_parity(args: argparse.Namespace, job: RasterizeJob) -> int:
    """``--parity``: compare with the devkit's rendering, print the table; -> 0 when every goal was
    measured and met, 1 otherwise (each problem one line on stderr)."""
    from rich.markup import escape

    from data.nuscenes_io import open_nuscenes
    from data.raster import LayerRasterizer, parity_report

    split, config = job.splits[0], job.config
    _, helper = open_nuscenes(job.dataroot, job.version)
    tokens = _parity_tokens(args, job)
    rasterizer = LayerRasterizer(job.dataroot, job.version, config)
    report = parity_report(rasterizer, helper, tokens, progress=not args.quiet)
    stdout.print(_parity_table(report, split, config))
    if report["devkit_failures"]:
        stdout.print(
            f"[yellow]the devkit itself failed on {len(report['devkit_failures'])} samples "
            f"(skipped): {escape(report['devkit_failures'][0])}",
            soft_wrap=True,
        )
    problems = parity_problems(report)
    report["goals_met"] = not problems
    report["problems"] = problems
    if args.parity_json:
        args.parity_json.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.parity_json, report, indent=2)
        stdout.print(f"wrote {args.parity_json}")
    if problems:
        for p in problems:
            fail("parity goal not shown", p, 1)
        return 1
    stdout.print("[green]every parity goal measured and met")
    return 0


def _folders(args: argparse.Namespace, job: RasterizeJob) -> list[tuple[Path, str]]:
    if args.cache is not None:
        return [(args.cache / s, s) for s in job.splits]
    if args.out is None:
        raise UsageError(
            "--out CACHE (one split's folder) or --cache ROOT (the folder data.cache names) is required, "
            "or use --parity N"
        )
    return [(args.out, job.splits[0])]


def _verify(args: argparse.Namespace, job: RasterizeJob) -> int:
    from data.cache import open_cache

    for folder, split in _folders(args, job):
        cache = open_cache(
            folder,
            config=job.config if job.geometry_given else None,
            dataroot=job.dataroot,
            version=job.version if (args.version or args.config) else None,
            split=split if (args.split or args.config) else None,
            verify="full",
        )
        h, w = cache.image_size
        stderr.print(
            f"{folder}: {len(cache)} samples of {cache.manifest['split']} at {h}x{w} px in "
            f"{len(cache.manifest['shards'])} shards; every shard's sha256 verified",
            soft_wrap=True,
        )
    return 0


def _build(args: argparse.Namespace, job: RasterizeJob, folders: list[tuple[Path, str]]) -> int:
    """Build (or resume) each folder's cache, or with ``--index-only`` only its sample index."""
    from data.cache import build_cache

    if args.index_only:
        from data.index import build_index

        for folder, split in folders:
            path = build_index(job.dataroot, job.version, split).save(folder / "index.npz")
            stderr.print(f"wrote {path}")
        return 0
    h, w = job.config.image_size
    for folder, split in folders:
        summary = build_cache(folder, job.dataroot, job.version, split, job.config, workers=args.workers,
                              shard_size=args.shard_size, force=args.force, progress=not args.quiet)
        state = "complete" if summary["complete"] else "partial (other ranks still working)"
        stderr.print(
            f"{summary['out']}: {split}, {summary['num_samples']} samples at {h}x{w} px in "
            f"{summary['num_shards']} shards, {summary['rendered']} rendered, {summary['reused']} "
            f"reused; {state}",
            soft_wrap=True,
        )
    return 0


def _rasterize(args: argparse.Namespace) -> int:
    job = resolve_job(args)
    if args.parity is not None:
        if args.parity <= 0:
            raise UsageError("--parity needs a positive number of samples")
        if job.dataroot is None:
            raise UsageError("--dataroot is required (or a --config that names one)")
        return run_parity(args, job)
    if args.workers < 1 or args.shard_size < 1:
        raise UsageError("--workers and --shard-size must be >= 1")
    folders = _folders(args, job)
    if args.verify:
        return _verify(args, job)
    if job.dataroot is None:
        raise UsageError("--dataroot is required (or a --config that names one)")
    return _build(args, job, folders)


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet rasterize``: 0; 2 for flags that do not go together or a bad config; 1 for a
    cache, split, dataroot or token that cannot be used, or a parity goal not shown (one line each)."""
    from data.atomic import describe_write_error, final_name
    from data.cache import CacheError
    from launch.config import ConfigError

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past `ulimit -f` a write fails (EFBIG), reported
    try:
        return _rasterize(args)
    except (UsageError, ConfigError) as exc:
        return fail("error", exc, 2)
    except (CacheError, ValueError, FileNotFoundError) as exc:  # bad split / dataroot / token / cache
        return fail("error", exc, 1)
    except OSError as exc:  # a failed write (no space, file size limit, read-only): the shards done are kept
        return fail("error", describe_write_error(exc, final_name(exc.filename or args.cache),
                                                  "rerun the command: it resumes"), 1)
