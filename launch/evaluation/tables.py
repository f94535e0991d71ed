"""Tables in the paper's layout: the devkit's flattened metric names as the paper's six columns, rows read
from evaluated run folders (with the commands that reproduce them), as markdown, JSON and rich tables."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from rich import box
from rich.table import Table

from data.atomic import atomic_write_json, atomic_write_text
from launch.runs import find_summary, folder_evaluate_command, train_command

# The paper's table layout: (column header, devkit flattened name).
PAPER_COLUMNS: tuple[tuple[str, str], ...] = (
    ("minADE5", "MinADEK_5"),
    ("minADE10", "MinADEK_10"),
    ("MissRateTop5", "MissRateTopK_2_5"),
    ("MissRateTop10", "MissRateTopK_2_10"),
    ("minFDE1", "MinFDEK_1"),
    ("offRoadRate", "OffRoadRate"),
)


def scalar_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """Flattened devkit metrics with one-element lists (``OffRoadRate``) unwrapped to floats."""
    out = {}
    for key, value in metrics.items():
        if isinstance(value, (list, tuple)):
            value = value[0] if len(value) == 1 else float("nan")
        out[key] = float(value)
    return out


def metrics_table(rows: dict[str, dict[str, Any]], title: str) -> Table:
    """A rich table in the paper's column layout; ``rows`` maps a label to flattened devkit metrics."""
    table = Table(title=title)
    table.add_column("method")
    for header, _ in PAPER_COLUMNS:
        table.add_column(header, justify="right")
    for label, metrics in rows.items():
        values = scalar_metrics(metrics)
        table.add_row(label, *(f"{values.get(key, math.nan):.3f}" for _, key in PAPER_COLUMNS))
    return table


def full_metrics_table(metrics: dict[str, Any], title: str) -> Table:
    """Every flattened devkit metric, one a row."""
    table = Table(title=title)
    table.add_column("metric (devkit name)")
    table.add_column("value", justify="right")
    for key, value in scalar_metrics(metrics).items():
        table.add_row(key, f"{value:.4f}")
    return table


@dataclass
class Row:
    """One table row: metrics (devkit flattened names) and how to reproduce them."""

    label: str
    run: str
    config: str | None
    arch: str
    metrics: dict[str, float] | None
    split: str | None
    commands: list[str]
    num_predictions: int | None = None
    ms_per_scene: float | None = None
    note: str = ""
    selected_on: str | None = None  # the split that chose the checkpoint (None: the latest weights)


def row_from_folder(path: Path, split: str | None, label: str | None = None) -> Row:
    """A row from a run (or baseline) folder evaluated by ``parallelnet evaluate``."""
    path = Path(path)
    summary_path = find_summary(path, split)
    if summary_path is None:
        cmd = folder_evaluate_command(path, split)
        return Row(
            label or path.name,
            str(path),
            None,
            "?",
            None,
            split,
            [cmd],
            note=f"not evaluated on {split or 'any split'}: `{cmd}`",
        )
    s = json.loads(summary_path.read_text())
    run_dir = Path(s.get("run") or path)
    commands = []
    if s.get("kind") == "run":
        commands.append(train_command(run_dir, s.get("config"), [], s.get("dataroot"), s.get("version")))
    commands.append(s.get("command") or folder_evaluate_command(run_dir, s.get("split")))
    timing = s.get("timing") or {}
    return Row(
        label or _default_label(s, run_dir),
        str(run_dir),
        s.get("config"),
        s.get("arch", "?"),
        scalar_metrics(s["metrics"]),
        s.get("split"),
        commands,
        s.get("num_predictions"),
        timing.get("ms_per_scene"),
        selected_on=s.get("selected_on"),
    )


def _default_label(summary: dict[str, Any], run_dir: Path) -> str:
    names = {
        "parallelnet": "ParallelNet",
        "mtp": "MTP",
        "covernet": "CoverNet",
        "physics_oracle": "Physics oracle",
        "constant_velocity": "Constant velocity",
    }
    arch = summary.get("arch", "")
    base = names.get(arch, arch or run_dir.name)
    return base if run_dir.name in (arch, base) else f"{base} ({run_dir.name})"


def _best(rows: list[Row]) -> dict[str, float]:
    best = {}
    for _, key in PAPER_COLUMNS:
        vals = [
            r.metrics[key] for r in rows if r.metrics and key in r.metrics and math.isfinite(r.metrics[key])
        ]
        if vals:
            best[key] = min(vals)  # every column of the paper's table is lower-is-better
    return best


def to_markdown(title: str, rows: list[Row], caption: str = "", context: str = "") -> str:
    """The paper's table layout in markdown (best value of each column in bold), then provenance."""
    best = _best(rows)
    head = "| Method | " + " | ".join(h for h, _ in PAPER_COLUMNS) + " | run | config |"
    lines = [f"### {title}", ""]
    if context:
        lines += [context, ""]
    lines += [head, "|" + "---|" * (len(PAPER_COLUMNS) + 3)]
    for r in rows:
        cells = []
        for _, key in PAPER_COLUMNS:
            if r.metrics is None or key not in r.metrics:
                cells.append("n/a")
                continue
            v = f"{r.metrics[key]:.3f}"
            cells.append(f"**{v}**" if len(rows) > 1 and r.metrics[key] == best.get(key) else v)
        lines.append(
            f"| {r.label} | "
            + " | ".join(cells)
            + f" | `{r.run}` | "
            + (f"`{r.config}`" if r.config else "devkit physics model")
            + " |"
        )
    if caption:
        lines += ["", f"*{caption}*"]
    lines += ["", "Reproduce:", ""]
    for r in rows:
        lines.append(f"- {r.label}:" + (f" ({r.note})" if r.note else ""))
        lines += [f"  - `{c}`" for c in r.commands]
    return "\n".join(lines) + "\n"


def to_rich(title: str, rows: list[Row]) -> Table:
    """The same table for the terminal."""
    best = _best(rows)
    table = Table(title=title, box=box.SIMPLE_HEAD, collapse_padding=True, pad_edge=False)  # runs: run_lines
    table.add_column("method", min_width=12)  # a long label wraps at its spaces
    for h, _ in PAPER_COLUMNS:  # numbers never wrap; long headers break before "Top" / "Rate"
        header = h.replace("MissRateTop", "MissRate\nTop").replace("offRoadRate", "offRoad\nRate")
        width = max(7, *(len(part) for part in header.split("\n")))
        table.add_column(header, justify="right", no_wrap=True, width=width)
    for r in rows:
        cells = []
        for _, key in PAPER_COLUMNS:
            if r.metrics is None or key not in r.metrics:
                cells.append("[dim]n/a[/]")
            else:
                v = f"{r.metrics[key]:.3f}"
                is_best = len(rows) > 1 and r.metrics[key] == best.get(key)
                cells.append(f"[bold green]{v}[/]" if is_best else v)
        table.add_row(r.label, *cells)
    return table


def run_lines(rows: list[Row]) -> list[str]:
    """``label: run folder`` a row, printed under the terminal table (a path never wraps inside a cell)."""
    return [f"{r.label}: {r.run}" for r in rows]


def write_tables(
    out_dir: Path, name: str, title: str, rows: list[Row], caption: str = "", context: str = ""
) -> tuple[Path, Path]:
    """``out_dir/<name>.md`` and ``out_dir/<name>.json`` (atomic writes)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / f"{name}.md"
    js = out_dir / f"{name}.json"
    atomic_write_json(
        js,
        {
            "title": title,
            "caption": caption,
            "context": context,
            "columns": [{"header": h, "devkit_name": k} for h, k in PAPER_COLUMNS],
            "rows": [asdict(r) for r in rows],
        },
        indent=2,
    )
    atomic_write_text(md, to_markdown(title, rows, caption, context))
    return md, js


class TableError(ValueError):
    """A table that cannot be made as asked; ``code`` is the command's exit code."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def check_rows(rows: list[Row], allow_selection_on_reported_split: bool = False) -> str:
    """Refuse rows scored on different splits, or whose checkpoint was chosen on the split they are scored
    on (a leak, unless allowed), with ``TableError``; -> the table's context line (its split)."""
    splits = sorted({r.split for r in rows if r.metrics is not None and r.split})
    if len(splits) > 1:
        raise TableError(f"rows come from different splits {splits}; pass --split")
    leaks = [r.label for r in rows if r.metrics is not None and r.selected_on and r.selected_on == r.split]
    if leaks and not allow_selection_on_reported_split:
        raise TableError(
            f"{', '.join(leaks)}: checkpoint chosen on {splits[0]!r}, the split the "
            "table reports; retrain selecting on train_val (data.val_split=train_val) or pass "
            "--allow-selection-on-reported-split"
        )
    return f"Split `{splits[0]}`." if splits else ""
