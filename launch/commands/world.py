"""Build an embedded SUMO world in the nuScenes format (--out), or check any nuScenes dataroot (--check).

parallelnet world --out worlds/mini --preset mini --seed 0
parallelnet world --out worlds/small --preset small
parallelnet world --check worlds/small            # also works on real nuScenes (--version v1.0-trainval)
parallelnet world --sweep 30 --preset mini --start 100 --results sweep.jsonl   # build + check 30 seeds
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from data.atomic import atomic_write_json, atomic_write_text
from data.world.presets import PRESETS
from launch.console import fail


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``parallelnet world``."""
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--out",
        type=Path,
        help="folder to write the dataroot into (built in a temporary sibling folder, renamed at the end)",
    )
    mode.add_argument(
        "--check",
        type=Path,
        metavar="DATAROOT",
        help="load DATAROOT with the devkit, check its invariants, print statistics and score "
        "the devkit's physics baselines on the val split (works on real nuScenes)",
    )
    mode.add_argument(
        "--sweep",
        type=int,
        metavar="N",
        help="build and check N consecutive seeds from --start (with --net-only: only netgenerate and "
        "the connectivity analysis) and print per seed and city: vehicle edges, connected share, "
        "repairs, challenge agents, GT off-road rate, physics-oracle MR1, build time",
    )
    parser.add_argument(
        "--preset",
        default="small",
        help=f"world size: {', '.join(PRESETS)} (mini -> v1.0-mini "
        "with mini_train/mini_val; small, full -> v1.0-trainval with train/train_val/val)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seeds the networks, traffic, SUMO and tokens; the same arguments give byte-identical JSON",
    )
    parser.add_argument(
        "--radius",
        type=float,
        default=60.0,
        help="annotate agents within this many metres of the ego vehicle",
    )
    parser.add_argument("--force", action="store_true", help="replace a non-empty --out folder")
    parser.add_argument(
        "--no-check", action="store_true", help="skip the check that --out runs after building"
    )
    parser.add_argument(
        "--version",
        default=None,
        help="with --check: the dataset version folder (unset: the only v1.0-* folder in DATAROOT)",
    )
    parser.add_argument(
        "--max-agents",
        type=int,
        default=None,
        help="with --check: score the baselines on at most this many val agents (evenly spaced; unset: all)",
    )
    parser.add_argument("--json", type=Path, default=None, help="with --check: also write the report as JSON")
    sweep = parser.add_argument_group("--sweep options")
    sweep.add_argument("--start", type=int, default=0, help="first seed of the sweep (default 0)")
    sweep.add_argument(
        "--net-only",
        action="store_true",
        help="run only the network stage (netgenerate, connectivity, regeneration or pruning): "
        "no SUMO run, no check",
    )
    sweep.add_argument(
        "--results",
        type=Path,
        default=None,
        help="JSON-lines file: seeds already in it are not run again (resume), new seeds are appended",
    )
    sweep.add_argument(
        "--work", type=Path, default=None, help="folder the sweep builds worlds in (default: a temporary one)"
    )
    sweep.add_argument("--keep", action="store_true", help="keep the sweep's worlds under --work")
    sweep.add_argument(
        "--markdown", type=Path, default=None, help="also write the per-seed table as Markdown to this file"
    )


def _summary(info: dict, out: Path, seconds: float, console: Console) -> None:
    table = Table(title=f"world {info['arguments']['preset']} (seed {info['arguments']['seed']}) -> {out}")
    for col in ("split", "scenes", "challenge agents"):
        table.add_column(col, justify="right" if col != "split" else "left")
    for split, entry in info["splits"].items():
        table.add_row(split, str(entry["scenes"]), str(entry["challenge_agents"]))
    console.print(table)
    cities = Table(title="cities")
    for col in ("location", "kind", "lanes", "simulated s", "SUMO agents", "lanes/connectors", "scenes"):
        cities.add_column(col)
    for loc, c in info["cities"].items():
        recs = c["map_records"]
        cities.add_row(
            loc,
            c["kind"],
            f"1-{c['max_lanes']}" if c["kind"] == "rand" else str(c["max_lanes"]),
            f"{c['simulated_s']:.0f}",
            str(sum(c["sumo_agents"].values())),
            f"{recs.get('lane', 0)}/{recs.get('lane_connector', 0)}",
            str(c["scenes"]),
        )
    console.print(cities)
    counts = ", ".join(
        f"{k} {v}"
        for k, v in info["counts"].items()
        if k in ("scene", "sample", "instance", "sample_annotation")
    )
    console.print(
        f"{info['version']}: {counts}; SUMO {info['sumo_version']}, devkit {info['devkit_version']}; "
        f"built in {seconds:.1f} s"
    )


def _run_sweep(args: argparse.Namespace, console: Console) -> int:
    from data.world.sweep import SweepConfig, markdown, print_sweep, run_sweep

    if args.sweep < 1:
        return fail("error", f"--sweep needs a positive number of seeds, got {args.sweep}", 2, console)
    if args.preset not in PRESETS:
        return fail("error", f"unknown world preset {args.preset!r}; choose one of: {', '.join(PRESETS)}", 2,
                    console)
    from data.world.network import SumoError, sumo_binary

    try:
        for binary in ("netgenerate", "netconvert", "sumo"):
            sumo_binary(binary)
    except SumoError as err:
        return fail("error", err, 2, console)
    cfg = SweepConfig(args.preset, args.start, args.sweep, args.net_only, args.results, args.work, args.keep)
    records = run_sweep(cfg, lambda m: console.log(m))
    print_sweep(records, console, args.net_only)
    if args.markdown is not None and not args.net_only:
        atomic_write_text(args.markdown, markdown(records))
    return 0 if all(r["ok"] for r in records) else 1


def run(args: argparse.Namespace) -> int:
    """Entry point of ``parallelnet world``; returns the exit code."""
    console = Console()
    if not console.is_terminal:
        console = Console(width=132)  # logs and pipes: keep the tables' numbers whole
    if args.sweep is not None:
        return _run_sweep(args, console if console.is_terminal else Console(width=170))
    if args.check is not None:
        from data.world.check import check_world, print_report

        report = check_world(
            args.check, version=args.version, max_agents=args.max_agents, progress=lambda m: console.log(m)
        )
        print_report(report, console)
        if args.json is not None:
            atomic_write_json(args.json, report.to_dict(), indent=1)
        return 0 if report.ok else 1

    from data.world.build import WorldExistsError, build_world
    from data.world.network import SumoError

    t0 = time.perf_counter()
    try:
        info = build_world(
            args.out,
            preset=args.preset,
            seed=args.seed,
            force=args.force,
            radius=args.radius,
            progress=lambda m: console.log(m),
        )
    except (WorldExistsError, SumoError, ValueError) as err:
        return fail("error", err, 2, console)
    except RuntimeError as err:  # e.g. too little traffic for the preset's scenes; nothing was left at --out
        return fail(f"build failed, nothing written to {args.out}", err, 1, console)
    _summary(info, args.out, time.perf_counter() - t0, console)
    if args.no_check:
        return 0
    from data.world.check import check_world, print_report

    report = check_world(args.out, version=info["version"], progress=lambda m: console.log(m))
    print_report(report, console)
    return 0 if report.ok else 1
