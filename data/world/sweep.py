"""Seed sweep: build and check consecutive seeds of a preset (or run only the network stage), tabulate.

    parallelnet world --sweep 30 --preset mini --start 100 --results sweep-mini.jsonl
    parallelnet world --sweep 200 --preset small --start 0 --net-only

Each seed is built into ``--work`` (a temporary folder unless given), checked with ``check_world``
and removed again (``--keep`` keeps it). With ``--results FILE`` every finished seed is appended to
FILE as one JSON line and seeds already there are not built again, so an interrupted sweep resumes
where it stopped. A seed that fails records its one-line error and the sweep goes on.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .network import MIN_CONNECTED_SHARE
from .presets import CITIES, LOCATIONS, get_preset


@dataclass(frozen=True)
class SweepConfig:
    """What ``run_sweep`` does: ``count`` seeds from ``start`` of ``preset``."""

    preset: str
    start: int
    count: int
    net_only: bool = False  # netgenerate + connectivity only: no SUMO run, no map, no check
    results: Path | None = None  # JSON-lines file: resume from it, append to it
    work: Path | None = None  # where worlds are built (default: a temporary folder)
    keep: bool = False  # keep the built worlds (under work)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.start, self.start + self.count))


def network_stage(preset: str, seed: int, workdir: Path) -> dict[str, dict[str, Any]]:
    """The network stage of a build for every city: ``CityNetwork.summary()`` plus its layout fingerprint."""
    from .network import generate_network, layout_fingerprint

    cfg = get_preset(preset)
    out = {}
    for location in LOCATIONS:
        wdir = workdir / location
        wdir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        city = generate_network(CITIES[location], cfg, seed, wdir)
        out[location] = {
            "kind": CITIES[location].kind,
            **city.summary(),
            "layout": layout_fingerprint(city.net_file),
            "seconds": round(time.perf_counter() - t0, 2),
        }
        shutil.rmtree(wdir)
    return out


def ground_truth_offroad(helper: Any, tokens: list[str]) -> float:
    """Fraction of ``tokens`` whose 6 s ground-truth future leaves the drivable area (devkit OffRoadRate)."""
    from nuscenes.eval.prediction.data_classes import Prediction

    from data.devkit_eval import LeanOffRoadRate

    if not tokens:
        return 0.0
    metric = LeanOffRoadRate(helper, [])
    off = 0.0
    for tok in tokens:
        inst, samp = tok.split("_")
        fut = helper.get_future_for_agent(inst, samp, 6, in_agent_frame=False)
        off += float(metric(None, Prediction(inst, samp, fut[None], np.ones(1)))[0])
    return off / len(tokens)


def _build_and_check(cfg: SweepConfig, seed: int, work: Path) -> dict[str, Any]:
    from data.nuscenes_io import default_splits, open_nuscenes, split_tokens

    from .build import build_world
    from .check import check_world

    out = work / f"{cfg.preset}-seed{seed}"
    t0 = time.perf_counter()
    info = build_world(out, preset=cfg.preset, seed=seed, force=True)
    build_s = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        report = check_world(out, version=info["version"])
        check_s = time.perf_counter() - t0
        _, helper = open_nuscenes(out, info["version"])
        all_tokens = [t for split in info["splits"] for t in split_tokens(split, out)]
        gt_all = ground_truth_offroad(helper, all_tokens)
    finally:
        if not cfg.keep:
            shutil.rmtree(out, ignore_errors=True)
    eval_split = default_splits(info["version"])[1]
    cities = {}
    for loc, c in info["cities"].items():
        per = report.baselines_by_location.get(loc, {})
        cities[loc] = {
            "kind": c["kind"],
            **c["network"],
            "repairs": sum(c["repairs"].values()),
            "challenge_agents": c["challenge_agents"],
            "eval_agents": per.get("agents", 0),
            "gt_offroad": per["ground_truth"]["OffRoadRate"] if per else None,
            "oracle_mr1": per["PhysicsOracle"]["MissRateTopK_2_1"] if per else None,
            "build_s": round(info["_timings_s"].get(f"city:{loc}", 0.0), 1),
        }
    base = report.baselines
    return {
        "ok": report.ok,
        "failures": report.failures,
        "build_s": round(build_s, 1),
        "check_s": round(check_s, 1),
        "eval_split": eval_split,
        "eval_agents": sum(c["eval_agents"] for c in cities.values()),
        "challenge_agents": sum(c["challenge_agents"] for c in cities.values()),
        "gt_offroad": base["ground_truth"]["OffRoadRate"] if base else None,
        "oracle_mr1": base["PhysicsOracle"]["MissRateTopK_2_1"] if base else None,
        "gt_offroad_all_splits": round(gt_all, 4),
        "cities": cities,
    }


def sweep_seed(cfg: SweepConfig, seed: int, work: Path) -> dict[str, Any]:
    """One seed's record: build + check (or the network stage only); a failure is recorded, not raised."""
    from .build import WorldExistsError
    from .network import SumoError

    record: dict[str, Any] = {"seed": seed, "preset": cfg.preset, "net_only": cfg.net_only}
    t0 = time.perf_counter()
    try:
        if cfg.net_only:
            wdir = work / f"net-{cfg.preset}-seed{seed}"
            cities = network_stage(cfg.preset, seed, wdir)
            shutil.rmtree(wdir, ignore_errors=True)
            record.update(
                ok=all(c["connected_share"] >= MIN_CONNECTED_SHARE for c in cities.values()), cities=cities
            )
        else:
            record.update(_build_and_check(cfg, seed, work))
    except (SumoError, RuntimeError, ValueError, WorldExistsError, OSError) as err:
        record.update(ok=False, error=f"{type(err).__name__}: {str(err).splitlines()[0]}")
    record["seconds"] = round(time.perf_counter() - t0, 1)
    return record


def _load(path: Path | None, cfg: SweepConfig) -> dict[int, dict[str, Any]]:
    if path is None or not path.exists():
        return {}
    done = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if rec.get("preset") == cfg.preset and bool(rec.get("net_only")) == cfg.net_only:
            done[int(rec["seed"])] = rec
    return done


def run_sweep(cfg: SweepConfig, say: Callable[[str], None]) -> list[dict[str, Any]]:
    """Records of every seed of ``cfg`` (resumed from ``cfg.results`` where already there), in seed order."""
    get_preset(cfg.preset)  # unknown preset -> ValueError before anything runs
    done = _load(cfg.results, cfg)
    tmp = None
    if cfg.work is None:
        tmp = Path(tempfile.mkdtemp(prefix="parallelnet-sweep-"))
    work = cfg.work or tmp
    assert work is not None
    work.mkdir(parents=True, exist_ok=True)
    try:
        for seed in cfg.seeds:
            if seed in done:
                continue
            say(f"seed {seed}: {'network stage' if cfg.net_only else 'build and check'}")
            rec = sweep_seed(cfg, seed, work)
            done[seed] = rec
            say(
                f"seed {seed}: {'ok' if rec['ok'] else 'FAILED'} in {rec['seconds']:.0f} s"
                + (f" ({rec['error']})" if "error" in rec else "")
                + (f" ({'; '.join(rec['failures'])})" if rec.get("failures") else "")
            )
            if cfg.results is not None:
                cfg.results.parent.mkdir(parents=True, exist_ok=True)
                with cfg.results.open("a") as fh:
                    fh.write(json.dumps(rec, sort_keys=True) + "\n")
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return [done[s] for s in cfg.seeds]


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Pass count, the lowest connected share, the highest GT off-road rate, the oracle MR1 range."""
    shares = [c["connected_share"] for r in records for c in r.get("cities", {}).values()]
    gt = [r["gt_offroad"] for r in records if r.get("gt_offroad") is not None]
    gt_all = [r["gt_offroad_all_splits"] for r in records if r.get("gt_offroad_all_splits") is not None]
    mr1 = [r["oracle_mr1"] for r in records if r.get("oracle_mr1") is not None]
    builds = [r["build_s"] for r in records if "build_s" in r]
    return {
        "seeds": len(records),
        "passed": sum(bool(r["ok"]) for r in records),
        "min_connected_share": min(shares) if shares else None,
        "max_gt_offroad": max(gt) if gt else None,
        "max_gt_offroad_all_splits": max(gt_all) if gt_all else None,
        "oracle_mr1_range": [min(mr1), max(mr1)] if mr1 else None,
        "max_net_attempts": max(
            (c["net_attempts"] for r in records for c in r.get("cities", {}).values()), default=None
        ),
        "pruned_cities": sum(
            1 for r in records for c in r.get("cities", {}).values() if c.get("pruned_edges", 0) > 0
        ),
        "build_s_range": [min(builds), max(builds)] if builds else None,
    }


def print_sweep(records: list[dict[str, Any]], console: Any, net_only: bool) -> None:
    """Per seed and city rows, then one row per seed and the sweep's summary line."""
    from rich.table import Table

    t = Table(title="per seed and city")
    cols = ["seed", "city", "kind", "vehicle edges", "connected", "attempts", "pruned"]
    if not net_only:
        cols += ["repairs", "challenge agents", "eval agents", "GT off-road", "oracle MR1", "build s"]
    else:
        cols += ["layout"]
    for col in cols:
        t.add_column(col, justify="left" if col in ("city", "kind", "layout") else "right")
    for r in records:
        for loc, c in r.get("cities", {}).items():
            short = loc.removeprefix("singapore-").removesuffix("-seaport")
            row = [
                str(r["seed"]),
                short,
                c["kind"],
                str(c["vehicle_edges"]),
                f"{c['connected_share']:.1%}",
                str(c["net_attempts"]),
                str(c["pruned_edges"]),
            ]
            if not net_only:
                row += [
                    str(c["repairs"]),
                    str(c["challenge_agents"]),
                    str(c["eval_agents"]),
                    _f(c["gt_offroad"], ".3f"),
                    _f(c["oracle_mr1"], ".3f"),
                    _f(c.get("build_s"), ".0f"),
                ]
            else:
                row += [c["layout"][:12]]
            t.add_row(*row)
        if "error" in r:
            t.add_row(str(r["seed"]), f"[red]{r['error']}[/red]", *[""] * (len(cols) - 2))
    console.print(t)
    if not net_only:
        console.print(seed_table(records))
    s = summarize(records)
    console.print(
        f"{s['passed']}/{s['seeds']} seeds passed; min connected share {_f(s['min_connected_share'], '.1%')}"
        + (
            ""
            if net_only
            else f"; max GT OffRoadRate (eval split) {_f(s['max_gt_offroad'], '.3f')}, all splits "
            f"{_f(s['max_gt_offroad_all_splits'], '.4f')}; oracle MR1 "
            + ("-" if s["oracle_mr1_range"] is None else "{:.3f}-{:.3f}".format(*s["oracle_mr1_range"]))
        )
    )


def seed_table(records: list[dict[str, Any]]) -> Any:
    """One row per seed (cities in LOCATIONS order): the table ``docs/world.md`` shows."""
    from rich.table import Table

    t = Table(title="per seed (cities: " + ", ".join(LOCATIONS) + ")")
    for col in seed_columns():
        t.add_column(col, justify="right")
    for row in seed_rows(records):
        t.add_row(*row)
    return t


def seed_columns() -> list[str]:
    return [
        "seed",
        "check",
        "vehicle edges",
        "min connected",
        "attempts",
        "repairs",
        "challenge agents",
        "GT off-road (eval)",
        "GT off-road (all splits)",
        "oracle MR1",
        "build s",
    ]


def seed_rows(records: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    for r in records:
        cities = [r["cities"][loc] for loc in LOCATIONS if loc in r.get("cities", {})]
        if not cities:
            rows.append([str(r["seed"]), "error", r.get("error", "")] + [""] * 8)
            continue
        rows.append(
            [
                str(r["seed"]),
                "pass" if r["ok"] else "FAIL",
                "/".join(str(c["vehicle_edges"]) for c in cities),
                f"{min(c['connected_share'] for c in cities):.1%}",
                "/".join(str(c["net_attempts"]) for c in cities),
                str(sum(c.get("repairs", 0) for c in cities)),
                str(r.get("challenge_agents", "-")),
                _f(r.get("gt_offroad"), ".3f"),
                _f(r.get("gt_offroad_all_splits"), ".4f"),
                _f(r.get("oracle_mr1"), ".3f"),
                _f(r.get("build_s"), ".0f"),
            ]
        )
    return rows


def markdown(records: list[dict[str, Any]]) -> str:
    """The per-seed table as Markdown."""
    cols = seed_columns()
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(row) + " |" for row in seed_rows(records)]
    return "\n".join(lines) + "\n"
