"""``report/REPORT.md`` of the demo: what ran (world, models, stages), the comparison table, the demo's
goal, ParallelNet against MTP, the paper's numbers for scale, what the numbers mean, the pictures."""

from __future__ import annotations

import json
import os
import platform
import shlex
import time
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_text
from launch import runs
from launch.evaluation.tables import PAPER_COLUMNS, scalar_metrics
from launch.experiments.demo import DemoPlan, Stage

# The paper's nuScenes val numbers (its Table 3), shown next to ours for scale only.
PAPER_TABLE = {
    "MTP": (2.93, 2.93, 0.90, 0.82, 9.23, 0.11),
    "CoverNet": (2.62, 1.92, 0.76, 0.64, 10.03, 0.13),
    "Physics oracle": (3.70, 3.70, 0.88, 0.88, 9.09, 0.12),
    "ParallelNet": (2.36, 1.76, 0.67, 0.60, 9.82, 0.08),
}
RUN_NAMES = {"ParallelNet (quick)": "parallelnet", "MTP (quick)": "mtp", "Physics oracle": "physics_oracle",
             "Constant velocity": "constant_velocity"}
PICTURES = (
    (
        "predictions.png",
        "ParallelNet: validation samples (figure 7 style): drivable+lane raster, "
        "agent (red), ground truth (black), top-5 modes (orange, opacity by probability); half the "
        "panels are the most-turning agents",
    ),
    ("predictions_mtp.png", "MTP baseline on the same samples"),
    (
        "fusion.png",
        "What the fusion does: per row one agent, the fused modes (left) beside each branch's own "
        "top-5 hypotheses over that branch's input, each panel with its minADE5",
    ),
    (
        "layers.png",
        "Layer inputs of one sample: the five base layers and the four branch inputs (figure 3)",
    ),
    ("curves.png", "Training curves from metrics.jsonl"),
    ("map.png", "The world map of the evaluated split with agent tracks"),
)


def _summary(run_dir: Path, split: str) -> dict[str, Any] | None:
    path = runs.summary_file(run_dir, split)
    return json.loads(path.read_text()) if path.is_file() else None


def _world_line(world: Path) -> str:
    info_path = world / "world.json"
    if not info_path.is_file():
        return f"`{world}`"
    info = json.loads(info_path.read_text())
    args = info.get("arguments", {})
    splits = info.get("splits", {})
    text = (
        f"`{world}` (preset `{args.get('preset', '?')}`, seed {args.get('seed', '?')}, SUMO "
        f"{info.get('sumo_version', '?')}"
    )
    if splits:
        text += "; " + ", ".join(
            f"{k}: {v.get('scenes', '?')} scenes / {v.get('challenge_agents', '?')} challenge agents"
            for k, v in splits.items()
        )
    return text + ")"


def goal_check(pn: dict[str, float] | None, cv: dict[str, float] | None) -> tuple[bool | None, str]:
    """The demo's goal: ParallelNet beats constant velocity on minADE5 and MissRateTop5."""
    if pn is None or cv is None:
        return None, "not available (a stage failed)"
    a = pn["MinADEK_5"] < cv["MinADEK_5"]
    b = pn["MissRateTopK_2_5"] < cv["MissRateTopK_2_5"]
    text = (
        f"minADE5 {pn['MinADEK_5']:.3f} vs {cv['MinADEK_5']:.3f} ({'better' if a else 'NOT better'}), "
        f"MissRateTop5 {pn['MissRateTopK_2_5']:.3f} vs {cv['MissRateTopK_2_5']:.3f} "
        f"({'better' if b else 'NOT better'})"
    )
    return a and b, text


def prediction_shape(run_dir: Path, split: str, k: int = 5) -> dict[str, float] | None:
    """Mode spread (``data.metrics.mode_spread`` of the ``k`` most probable modes, m) and roughness (mean
    norm of the second difference of each mode's 12 points, m) of a run's submission; both are unchanged
    by the global frame the submission is written in. None without a submission."""
    import numpy as np

    from data.metrics import mode_spread, roughness

    path = runs.submission_file(run_dir, split)
    if not path.is_file():
        return None
    sub = json.loads(path.read_text())
    traj = np.asarray([x["prediction"] for x in sub], dtype=np.float64)  # [B, K, 12, 2]
    probs = np.asarray([x["probabilities"] for x in sub], dtype=np.float64)  # [B, K]
    return {"spread": mode_spread(traj, probs, k), "roughness": roughness(traj, from_origin=False)}


def versus_mtp(pn: dict[str, float] | None, mtp: dict[str, float] | None,
               shapes: dict[str, dict[str, float] | None], steps: int | None) -> str:
    """One paragraph: ParallelNet against MTP at the demo's budget, as ratios (the paper's are 0.81x
    minADE5 and 0.74x MissRateTop5 on nuScenes), with both models' mode spread and roughness."""
    if pn is None or mtp is None:
        return "ParallelNet vs MTP: not available (a stage failed)."
    budget = f"{steps} training steps each" if steps else "the demo's budget"
    parts = []
    columns = (("MinADEK_5", "minADE5"), ("MissRateTopK_2_5", "MissRateTop5"), ("MinFDEK_1", "minFDE1"),
               ("OffRoadRate", "OffRoadRate"))
    for key, name in columns:
        a, b = pn[key], mtp[key]
        parts.append(f"{name} {a:.3f} vs {b:.3f} ({a / b:.2f}x)" if b else f"{name} {a:.3f} vs {b:.3f}")
    text = f"**ParallelNet vs MTP at {budget}**: " + ", ".join(parts) + " (lower is better)."
    sp, sm = shapes.get("ParallelNet (quick)"), shapes.get("MTP (quick)")
    if sp and sm:
        text += (f" Mode spread (mean pairwise distance of the 5 most probable modes' end points): "
                 f"{sp['spread']:.1f} m vs {sm['spread']:.1f} m; roughness (mean norm of a mode's second "
                 f"difference; a zig-zag reads high) {sp['roughness']:.2f} m vs {sm['roughness']:.2f} m.")
    return text + (" The paper's ParallelNet reaches 0.81x MTP's minADE5 and 0.74x its MissRateTop5 on "
                   "nuScenes after full training; at this budget the comparison says little about that.")


def _what_ran(p: DemoPlan, summaries: dict[str, dict[str, Any] | None], stages: list[Stage]) -> list[str]:
    lines = ["## What ran", "", f"- World: {_world_line(p.world)}, version `{p.version}`, evaluated split "
             f"`{p.split}`."]
    for k in ("ParallelNet (quick)", "MTP (quick)"):
        s = summaries[k]
        if s:
            t = s.get("timing") or {}
            lines.append(
                f"- {k}: run `{s['run']}`, {s['num_modes']} modes, branches "
                f"{', '.join(f'`{b}`' for b in s.get('branch_layers', []))}; inference "
                f"{t.get('ms_per_scene', float('nan')):.2f} ms/scene at batch "
                f"{t.get('batch_size', '?')} "
                f"({t.get('threads', '?')} threads, {t.get('device', 'cpu')}; model forward only)."
            )
    lines += ["", "Stages (each one `parallelnet` command in its own process):", "",
              "| stage | status | time | command |", "|---|---|---|---|"]
    for s in stages:
        cmd = " ".join(shlex.quote(a) for a in s.argv)
        lines.append(f"| {s.name} | {s.status} | {s.seconds:.0f} s | `{cmd}` |")
    return lines


def _results(p: DemoPlan, metrics: dict[str, dict[str, float] | None],
             stages: list[Stage]) -> tuple[list[str], bool | None]:
    """The comparison table, the goal, ParallelNet vs MTP and the paper's table; -> lines, goal met."""
    tables_md = p.report / "tables" / "demo.md"
    lines = ["", "## Results (nuScenes devkit `compute_metrics`, `predict_2020_icra` config)", ""]
    if tables_md.is_file():
        table = tables_md.read_text().split("\nReproduce:", 1)[0]  # compare's rebuilt commands drop --nproc
        lines += [table.replace("### ", "#### "), *_reproduce_lines(stages), ""]
    else:
        lines += ["(the comparison table was not written: see the stage table)", ""]
    ok, goal_text = goal_check(metrics["ParallelNet (quick)"], metrics["Constant velocity"])
    lines += [
        f"**Demo goal** (ParallelNet beats constant velocity on minADE5 and MissRateTop5): "
        f"{'met' if ok else ('NOT met' if ok is False else 'unknown')}: {goal_text}.",
        "",
    ]
    shapes = {k: prediction_shape(p.runs / RUN_NAMES[k], p.split)
              for k in ("ParallelNet (quick)", "MTP (quick)")}
    steps = runs.last_step(p.runs / "parallelnet")
    lines += [versus_mtp(metrics["ParallelNet (quick)"], metrics["MTP (quick)"], shapes, steps), ""]
    lines += [
        "For scale only, the paper's numbers on real nuScenes val (its Table 3, challenge leaderboard):",
        "",
        "| Method | " + " | ".join(h for h, _ in PAPER_COLUMNS) + " |",
        "|" + "---|" * (len(PAPER_COLUMNS) + 1),
    ]
    for name, vals in PAPER_TABLE.items():
        lines.append(f"| {name} (paper, nuScenes) | " + " | ".join(f"{v:.2f}" for v in vals) + " |")
    return lines, ok


def _meaning(ok: bool | None) -> list[str]:
    """What the numbers mean and what they do not (a fixed text; its last point depends on the goal)."""
    return [
        "",
        "## What these numbers mean, and what they do not",
        "",
        "- They are the official devkit metrics (minADE_k / minFDE_k: metres, best of the k most "
        "probable modes; MissRateTopK: fraction of agents whose k most probable modes all stray "
        ">= 2 m from the ground truth at some step; OffRoadRate: fraction of modes leaving the "
        "drivable area) computed on the submission file in `runs/*/eval/*/submission.json`, which the "
        "devkit's own `python -m nuscenes.eval.prediction.compute_metrics` scores to the same values "
        "(OffRoadRate here through the memory-lean variant tested equal to the devkit's class).",
        "- They are **not nuScenes results**. The data is a SUMO-simulated city written in the "
        "nuScenes format: simulated drivers follow lanes and signals far more regularly than real "
        "ones, the maps are generated networks, and the split is small. Do not put these numbers "
        "next to leaderboard entries; the paper's table above is there for scale only.",
        "- The models are the `quick` preset (small rasters, MobileNetV2 at width 0.25, minutes of "
        "CPU training), not the paper's configuration; the ranking between ParallelNet and MTP at "
        "this budget says little about the ranking at the paper's budget. The physics oracle "
        "picks its kinematic model with the ground truth: it is an upper bound for one-mode physics, "
        "not a fair competitor.",
        "- The inference timing is the model's forward pass on this CPU at batch 100, rasterization "
        "excluded; the paper's 5.4 ms/scene is on a V100 GPU.",
        "- What they do show: the whole pipeline (world -> rasters -> branch-parallel training -> "
        "challenge submission -> devkit scores) runs end to end on a fresh clone"
        + (
            ", and a ParallelNet trained for minutes on a CPU predicts multi-modal futures that beat "
            "constant velocity on minADE5 and MissRateTop5 on this world."
            if ok
            else "; this run did not reach the demo goal (see above), so it shows no more than that."
        ),
        "",
    ]


def _wall_time(stages: list[Stage], total_s: float) -> str:
    """The demo's time: its stages' own times added up, and this invocation's when stages ran earlier."""
    whole = sum(s.seconds for s in stages)
    earlier = [s for s in stages if s.earlier]
    if not earlier:
        return f"Total wall time {total_s / 60:.1f} min."
    unknown = sum(1 for s in earlier if not s.seconds)
    text = (f"The stages took {whole / 60:.1f} min in all, {len(earlier)} of them in an earlier "
            f"`parallelnet demo`; this one ran {total_s / 60:.1f} min.")
    return text + (f" ({unknown} earlier stage times were not recorded.)" if unknown else "")


def _reproduce_lines(stages: list[Stage]) -> list[str]:
    """Each row's commands, as the stages that made it ran them (``--nproc`` and every flag kept)."""
    lines = ["Reproduce (the commands that made each row):", ""]
    for label in RUN_NAMES:
        made = [s for s in stages if s.name.startswith(("train ", "evaluate "))
                and s.name.split(" ", 1)[1].lower() == label.split(" (")[0].lower()]
        if made:
            lines.append(f"- {label}:")
            lines += [f"  - `{' '.join(shlex.quote(a) for a in s.argv)}`" for s in made]
    return lines


def write_report(p: DemoPlan, stages: list[Stage], total_s: float) -> Path:
    """``report/REPORT.md``: what ran, the table, the goal, the pictures, what the numbers mean."""
    summaries = {k: _summary(p.runs / name, p.split) for k, name in RUN_NAMES.items()}
    metrics = {k: scalar_metrics(s["metrics"]) if s else None for k, s in summaries.items()}
    lines = ["# ParallelNet demo report", ""]
    lines += [
        f"Generated by `parallelnet demo` on {time.strftime('%Y-%m-%d %H:%M %Z')}; machine: "
        f"{platform.machine()} CPU, {os.cpu_count()} cores, Python {platform.python_version()}, "
        f"{platform.system()}. {_wall_time(stages, total_s)}",
        "",
    ]
    lines += _what_ran(p, summaries, stages)
    results, ok = _results(p, metrics, stages)
    lines += results + _meaning(ok)
    figs = p.report / "figures"
    lines += ["## Pictures", ""]
    for name, caption in PICTURES:
        if (figs / name).is_file():
            lines += [f"![{name}](figures/{name})", "", f"*{caption}.*", ""]
    lines += ["## Reproduce", "", "```", "make demo", "# or stage by stage:"]
    lines += [" ".join(shlex.quote(a) for a in s.argv) for s in stages]  # as each stage ran
    lines += ["```", ""]
    p.report.mkdir(parents=True, exist_ok=True)
    out = p.report / "REPORT.md"
    atomic_write_text(out, "\n".join(lines))
    return out
