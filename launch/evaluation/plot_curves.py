"""Training curves from runs' ``metrics.jsonl``: the output modes' training loss, validation displacement
errors and miss rates, training throughput, against the step (matplotlib, Agg backend).

The loss panel draws one definition for every run: the MTP loss of the model's output modes (ParallelNet's
``fused`` term; its total adds the branches' auxiliary losses and is not comparable). Validation values are
points (joined only when there are more than three); a ``_10`` metric that equals its ``_5`` at every
point (a model with K = 5 modes) is drawn once; the validation split and its sample cap are named."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data.atomic import read_jsonl  # noqa: E402
from launch.evaluation.plots import VisualizeError  # noqa: E402
from launch.runs import config_file, metrics_file  # noqa: E402

_VAL_KEYS = ("minADE_5", "minADE_10", "MissRate_5", "MissRate_10", "minFDE_1")


def read_metrics_jsonl(path: Path) -> list[dict[str, Any]]:
    """Rows of a run's ``metrics.jsonl`` (a partial last line from a live run is skipped)."""
    return read_jsonl(path)


def _val_value(row: dict[str, Any], key: str) -> float | None:
    for k in (f"val_{key}", key, f"val/{key}"):
        if k in row and isinstance(row[k], int | float):
            return float(row[k])
    val = row.get("val")
    if isinstance(val, dict) and isinstance(val.get(key), int | float):
        return float(val[key])
    return None


def plot_training_curves(runs: dict[str, Path]) -> plt.Figure:
    """Training loss, validation displacement errors, validation miss rates and throughput against the
    step; one colour a run, one line style a metric (markers when there are few points).

    :raises VisualizeError: a run without ``metrics.jsonl``."""
    fig, axes = plt.subplots(1, 4, figsize=(19, 4.4), layout="constrained")
    colors = plt.get_cmap("tab10")
    any_val = False
    for r_i, (label, run_dir) in enumerate(runs.items()):
        path = metrics_file(run_dir)
        if not path.is_file():
            raise VisualizeError(f"{path} does not exist; train the run first (`parallelnet train`)")
        any_val |= _plot_run(axes, label, read_metrics_jsonl(path), colors(r_i % 10))
    _finish_axes(axes, any_val, sorted({validation_of(Path(d)) for d in runs.values()}))
    return fig


def validation_of(run_dir: Path) -> str:
    """``SPLIT, N agents`` or ``SPLIT, all agents``: what a run validates on (its ``config.toml``)."""
    try:
        data = tomllib.loads(config_file(run_dir).read_text()).get("data", {})
    except (OSError, tomllib.TOMLDecodeError):
        return "?"
    split = data.get("val_split") or "the version's validation split"
    cap = int(data.get("max_val_samples") or 0)
    return f"{split}, {cap} agents" if cap else f"{split}, all agents"


def _plot_run(axes: Any, label: str, rows: list[dict[str, Any]], color: Any) -> bool:
    """One run's curves on the four axes; -> whether it had validation values."""
    ax_loss, ax_ade, ax_mr, ax_thr = axes
    is_val = [r.get("kind") == "val" or "val_loss" in r or _val_value(r, "minADE_5") is not None
              for r in rows]
    train = [r for r, v in zip(rows, is_val, strict=True) if not v and "loss" in r and "step" in r]
    val = [r for r, v in zip(rows, is_val, strict=True) if v]
    if train:
        _plot_train(ax_loss, ax_thr, label, train, color)
    any_val = False
    for ax, keys in (
        (ax_ade, (("minADE_5", "-o"), ("minADE_10", "--s"), ("minFDE_1", ":^"))),
        (ax_mr, (("MissRate_5", "-o"), ("MissRate_10", "--s"))),
    ):
        series = {key: [(r.get("step", i), _val_value(r, key)) for i, r in enumerate(val)
                        if _val_value(r, key) is not None] for key, _ in keys}
        for key, style in keys:
            pts, twin = series[key], series.get(key.replace("_10", "_5"))
            if not pts or (key.endswith("_10") and pts == twin):
                continue  # nothing, or the same values as the K = 5 metric (a model of 5 modes)
            any_val = True
            same = key.endswith("_5") and pts == series.get(key.replace("_5", "_10"))
            name = f"{label} {key}" + (f" (= {key[:-2]}_10)" if same else "")
            ax.plot(*zip(*pts, strict=True), style if len(pts) > 3 else style[-1], color=color, ms=6,
                    label=name)
    return any_val


def _plot_train(ax_loss: Any, ax_thr: Any, label: str, train: list[dict[str, Any]], color: Any) -> None:
    """The training loss (smoothed when there are many points) and the throughput of one run."""
    steps = np.array([r["step"] for r in train])
    term = "fused" if all("fused" in r for r in train) else "loss"  # the output modes' MTP loss
    loss = np.array([r[term] for r in train], dtype=np.float64)
    few = len(loss) < 20
    ax_loss.plot(steps, loss, "-o" if few else "-", color=color, alpha=1.0 if few else 0.3, lw=1, ms=4,
                 label=label if few else None)
    if not few:
        w = max(2, len(loss) // 20)
        smooth = np.convolve(loss, np.ones(w) / w, mode="valid")
        ax_loss.plot(steps[w - 1 :], smooth, color=color, lw=2, label=f"{label} (mean of {w})")
    thr = [(r["step"], r["samples_per_s"]) for r in train if "samples_per_s" in r]
    if thr:
        ax_thr.plot(*zip(*thr, strict=True), "-o" if len(thr) < 20 else "-", ms=4, color=color, label=label)


def _finish_axes(axes: Any, any_val: bool, validation: list[str]) -> None:
    ax_loss, ax_ade, ax_mr, ax_thr = axes
    ax_loss.set(title="training loss of the output modes (MTP loss)", xlabel="step", ylabel="loss")
    ax_loss.set_yscale("log")
    on = "; ".join(validation)
    ax_ade.set(title=f"validation displacement\n({on})", xlabel="step", ylabel="metres")
    ax_mr.set(title=f"validation miss rate (2 m)\n({on})", xlabel="step", ylabel="fraction", ylim=(0, 1.02))
    ax_thr.set(title="training throughput", xlabel="step", ylabel="samples/s")
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    if not any_val:
        for ax in (ax_ade, ax_mr):
            ax.text(0.5, 0.5, "no validation rows yet", ha="center", va="center", transform=ax.transAxes)
