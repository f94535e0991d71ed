"""The report of ``data.world.check.check_world``: each invariant checked, the statistics, the baselines'
scores, and ``print_report`` (rich tables)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

PAPER_PHYSICS_ORACLE_MISSRATE_2_1 = 0.88  # nuScenes val, as reported in the paper
MIN_ORACLE_MISSRATE = 0.5
MAX_ORACLE_MISSRATE = 0.95  # above it almost nothing in the world follows simple physics
MAX_GT_OFFROAD = 0.01
TURN_DEG = 30.0


@dataclass
class Check:
    """One invariant: its name, whether it holds, and a short detail (counts or the first offenders)."""

    name: str
    ok: bool
    detail: str = ""


@dataclass
class CheckReport:
    """Outcome of ``check_world``; ``ok`` is True when every invariant holds."""

    dataroot: str
    version: str
    embedded_world: bool
    checks: list[Check] = field(default_factory=list)
    splits: dict[str, dict[str, Any]] = field(default_factory=dict)
    baselines: dict[str, dict[str, Any]] = field(default_factory=dict)
    # map location -> {"agents": n, model name -> metrics} on the eval split's agents of that location
    baselines_by_location: dict[str, dict[str, Any]] = field(default_factory=dict)
    eval_split: str = ""

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failures(self) -> list[str]:
        return [f"{c.name}: {c.detail}" for c in self.checks if not c.ok]

    def add(self, name: str, ok: bool, detail: str = "") -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        return bool(ok)

    def to_dict(self) -> dict[str, Any]:
        return {
            "dataroot": self.dataroot,
            "version": self.version,
            "embedded_world": self.embedded_world,
            "ok": self.ok,
            "checks": [c.__dict__ for c in self.checks],
            "splits": self.splits,
            "baselines": self.baselines,
            "baselines_by_location": self.baselines_by_location,
            "eval_split": self.eval_split,
        }


def yaw_of(q: list[float]) -> float:
    w, _x, _y, z = q
    return 2.0 * math.atan2(z, w)


def angle_diff(a: float, b: float) -> float:
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def listed(items: list[str], n: int = 3) -> str:
    return ", ".join(items[:n]) + (f" (+{len(items) - n} more)" if len(items) > n else "")


SPLIT_COLUMNS = ("split", "scenes", "samples", "agents", "challenge agents", "speed m/s p10/p50/p90",
                 "|heading change 6 s| deg p10/p50/p90", "turning (>30 deg)")
BASELINE_KEYS = ("MinADEK_1", "MinFDEK_1", "MissRateTopK_2_1", "OffRoadRate")


def _splits_table(report: CheckReport) -> Any:
    from rich.table import Table

    s = Table(title="splits")
    for col in SPLIT_COLUMNS:
        s.add_column(col, overflow="fold")
    for name, st in report.splits.items():
        s.add_row(
            name, str(st["scenes"]), str(st["samples"]), str(st["agents"]), str(st["challenge_agents"]),
            "/".join(map(str, st["speed_mps_p10_p50_p90"])),
            "/".join(map(str, st["heading_change_6s_deg_p10_p50_p90"])),
            f"{st['turning_fraction']:.1%}",
        )
    return s


def _print_baselines(report: CheckReport, console: Any) -> None:
    from rich.table import Table

    b = Table(title=f"devkit baselines on {report.eval_split} (predict_2020_icra, lean OffRoadRate)")
    b.add_column("model")
    for k in BASELINE_KEYS:
        b.add_column(k)
    for name, m in report.baselines.items():
        b.add_row(name, *(f"{m[k]:.3f}" for k in BASELINE_KEYS))
    console.print(b)
    if len(report.baselines_by_location) > 1:
        c = Table(title=f"per map location on {report.eval_split}")
        for col in ("location", "agents", "ground truth OffRoadRate", "PhysicsOracle MissRateTopK_2_1"):
            c.add_column(col)
        for loc, entry in report.baselines_by_location.items():
            c.add_row(loc, str(entry["agents"]), f"{entry['ground_truth']['OffRoadRate']:.3f}",
                      f"{entry['PhysicsOracle']['MissRateTopK_2_1']:.3f}")
        console.print(c)
    console.print(
        f"physics oracle MissRateTopK_2_1: {report.baselines['PhysicsOracle']['MissRateTopK_2_1']:.3f} "
        f"(paper, real nuScenes val: {PAPER_PHYSICS_ORACLE_MISSRATE_2_1})"
    )


def print_report(report: CheckReport, console: Any) -> None:
    """Rich tables: invariants, per-split statistics, baseline metrics."""
    from rich.table import Table

    t = Table(title=f"check {report.dataroot} ({report.version})")
    t.add_column("invariant")
    t.add_column("ok")
    t.add_column("detail", overflow="fold")
    for c in report.checks:
        t.add_row(c.name, "[green]yes[/green]" if c.ok else "[red]NO[/red]", c.detail)
    console.print(t)
    if report.splits:
        console.print(_splits_table(report))
    if report.baselines:
        _print_baselines(report, console)
    console.print(
        "[green]all invariants hold[/green]"
        if report.ok
        else f"[red]{len(report.failures)} invariant(s) failed[/red]"
    )
