"""One traced step of every rank as a Gantt chart (ranks as rows), and what each rank spent it on.

    traces = [load_trace(p) for p in sorted(folder.glob("trace-rank*.json"))]   # Tracer.write's files
    draw_gantt(traces, step, folder / "step.png", title)
    breakdown(traces[0], step)   # {"step_ms":..., "forward_ms":..., "wait_ms":..., "idle_ms":...}

Colours are the span categories of ``launch.training.trace``; the white gaps inside a step are time the
tracer did not see (Python between spans, allocator, the autograd engine's own work); a data wait (the
loader, between two traced steps) is drawn before its step.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from data.atomic import atomic_path


@dataclass
class StepTrace:
    """The spans of one rank read back from its JSON: ``(name, cat, step, start_s, end_s)`` rows."""

    rank: int
    spans: list[tuple[str, str, int, float, float]]


def load_trace(path: Path) -> StepTrace:
    """A ``trace-rank{r}.json`` written by :meth:`Tracer.write`."""
    doc = json.loads(Path(path).read_text())
    rows = [(e["name"], e["cat"], int(e["args"]["step"]), e["ts"] / 1e6, (e["ts"] + e["dur"]) / 1e6)
            for e in doc["traceEvents"] if e.get("ph") == "X"]
    return StepTrace(int(doc["otherData"]["rank"]), rows)



COLOURS = {
    "forward": "#4c72b0", "backward": "#dd8452", "fusion": "#55a868", "loss": "#8c8c3c",
    "wait": "#c44e52", "send": "#8172b3", "collective": "#937860", "optimizer": "#7f7f7f",
    "data": "#64b5cd",
}
LEGEND = {
    "forward": "branch forward", "backward": "branch backward", "fusion": "fusion fwd / fusion+loss bwd",
    "loss": "loss", "wait": "wait (send / recv)", "send": "send post", "collective": "all-reduce",
    "optimizer": "optimizer step", "data": "data wait",
}


def _step_spans(trace: StepTrace, step: int) -> list[tuple[str, str, float, float]]:
    return [(n, c, a, b) for n, c, s, a, b in trace.spans if s == step]


def _union(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, float("-inf")
    for a, b in sorted(intervals):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def breakdown(trace: StepTrace, step: int) -> dict[str, float]:
    """Milliseconds of ``step`` on one rank: the step, each category (overlaps counted once within a
    category), ``busy`` (any work but waits), ``wait`` and ``idle`` (inside the step, no span at all).

    :raises ValueError: ``step`` was not traced on this rank."""
    spans = _step_spans(trace, step)
    steps = [(a, b) for _, c, a, b in spans if c == "step"]
    if not steps:
        raise ValueError(f"step {step} is not in rank {trace.rank}'s trace")
    s0, s1 = steps[0]
    inside = [(n, c, max(a, s0), min(b, s1)) for n, c, a, b in spans if c not in ("step", "data")]
    out = {"step_ms": 1000 * (s1 - s0)}
    for cat in COLOURS:
        if cat != "data":
            out[f"{cat}_ms"] = 1000 * _union([(a, b) for _, c, a, b in inside if c == cat])
    out["data_ms"] = 1000 * sum(b - a for _, c, a, b in spans if c == "data")
    out["busy_ms"] = 1000 * _union([(a, b) for _, c, a, b in inside if c not in ("wait",)])
    out["idle_ms"] = out["step_ms"] - 1000 * _union([(a, b) for _, _, a, b in inside])
    return out


def draw_gantt(traces: list[StepTrace], step: int, path: Path, title: str) -> None:
    """``path``: ``step`` of every rank on one time axis (ms from the earliest rank's step start)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    traces = sorted(traces, key=lambda t: t.rank)
    t0 = min(a for t in traces for _, c, a, _ in _step_spans(t, step) if c == "step")
    fig, ax = plt.subplots(figsize=(11, 1.2 + 0.75 * len(traces)))
    for row, tr in enumerate(traces):
        y = len(traces) - 1 - row
        for name, cat, a, b in _step_spans(tr, step):
            if cat == "step":
                ax.broken_barh([(1000 * (a - t0), 1000 * (b - a))], (y - 0.42, 0.84), facecolors="none",
                               edgecolors="black", linewidth=0.8)
                continue
            lane = (y - 0.35, 0.7) if cat not in ("send", "collective") else (y - 0.42, 0.2)
            ax.broken_barh([(1000 * (a - t0), 1000 * (b - a))], lane, facecolors=COLOURS[cat],
                           edgecolors="white", linewidth=0.3)
            if 1000 * (b - a) > 0.06 * _span_ms(traces, step) and cat in ("forward", "backward", "fusion"):
                short = name.replace(" forward", " fwd").replace(" backward", " bwd")
                ax.text(1000 * ((a + b) / 2 - t0), y, short, ha="center", va="center", fontsize=7,
                        color="white")
        bd = breakdown(tr, step)
        ax.text(1000 * (max(b for *_, b in _step_spans(tr, step)) - t0), y + 0.3,
                f" busy {bd['busy_ms']:.0f} / wait {bd['wait_ms']:.0f} / untraced {bd['idle_ms']:.0f} ms",
                fontsize=7, va="center")
    ax.set_yticks(range(len(traces)), [f"rank {t.rank}" for t in reversed(traces)])
    ax.set_xlabel(f"ms since step {step} began (earliest rank; a data wait comes before its step)")
    ax.set_title(title, fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    used = {c for t in traces for _, c, *_ in _step_spans(t, step)}
    ax.legend(handles=[Patch(color=COLOURS[c], label=LEGEND[c]) for c in COLOURS if c in used],
              fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=5, frameon=False)
    ax.margins(x=0.12)
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def _span_ms(traces: list[StepTrace], step: int) -> float:
    ends = [(a, b) for t in traces for _, c, a, b in _step_spans(t, step) if c == "step"]
    return 1000 * (max(b for _, b in ends) - min(a for a, _ in ends))


def step_summary(traces: list[StepTrace], step: int) -> list[dict[str, Any]]:
    """:func:`breakdown` of every rank, with its rank."""
    return [{"rank": t.rank, **breakdown(t, step)} for t in sorted(traces, key=lambda t: t.rank)]
