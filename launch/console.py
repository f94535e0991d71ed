"""The commands' terminal: ``stdout`` for tables, ``stderr`` for errors and progress, ``fail``, which prints
an error as the one unbroken line a command ends with and returns its exit code, and ``StepProgress``.

    return fail("evaluate", err)      # "evaluate: <message>" on stderr, exit code 2
    with StepProgress("train", total=550, per_step=32) as bar:
        bar.update(completed=step, info=f"loss {loss:.3f}")

``StepProgress`` is a live rich bar on a terminal; anywhere else (a log file, CI, a cluster job) it prints a
plain line every ``every_s`` seconds and one at the end: ``train 120/550 (22%) | 41.3 samples/s |
loss 3.210 | elapsed 1:02 | ETA 3:40``. A progress entered while another is live in the same process (the
validation inside training) shows as a second row of that bar, or its own plain lines.
"""

from __future__ import annotations

import math
import time
from typing import Any

from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

stdout = Console()
stderr = Console(stderr=True, soft_wrap=True)  # an error is one unbroken line


def one_line(message: object) -> str:
    """``message`` as text on one line (runs of whitespace, newlines included, become one space)."""
    return " ".join(str(message).split())


def fail(label: str, err: BaseException | str, code: int = 2, console: Console | None = None) -> int:
    """Print ``label: message`` (``label`` in red; the message taken literally, no markup) on ``console``
    (default: ``stderr``); -> ``code``."""
    (console or stderr).print(f"[bold red]{label}:[/] {escape(one_line(err))}", highlight=False)
    return code


def clock(seconds: float) -> str:
    """``seconds`` as ``m:ss`` or ``h:mm:ss`` (``-:--`` when unknown)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "-:--"
    s = int(round(seconds))
    h, m = divmod(s, 3600)
    return f"{h}:{m // 60:02d}:{m % 60:02d}" if h else f"{m // 60}:{m % 60:02d}"


_live: list[StepProgress] = []  # the entered, enabled progresses of this process, outermost first


def progress_active() -> bool:
    """Whether a ``StepProgress`` is live in this process (a nested one then shows inside it)."""
    return bool(_live)


class StepProgress:
    """Progress over ``total`` steps of ``per_step`` samples each (``per_step=0``: no samples/s).

    Also answers the part of rich's ``Progress`` interface ``launch.training.fit`` uses (``add_task``,
    ``update(task, ...)``, ``advance(task)``) so either can stand behind a loop. Disabled, it does nothing.
    Nothing is printed on an exception (an error stays the command's last line)."""

    def __init__(self, label: str, total: int = 0, *, console: Console | None = None,
                 enabled: bool = True, per_step: int = 0, completed: int = 0, every_s: float = 5.0,
                 transient: bool = False) -> None:
        self.label, self.total, self.per_step, self.every_s = label, int(total), int(per_step), every_s
        self.console, self.enabled, self.transient = console, enabled, transient  # None: the parent's
        self.completed = self.start_completed = int(completed)
        self.info = ""
        self.t0 = self.t_line = time.perf_counter()
        self.line_completed = self.completed
        self.rich: Progress | None = None
        self.task: Any = None
        self.parent: StepProgress | None = None

    # ---------------------------------------------------------------------------------- rich's interface
    def add_task(self, description: str = "", total: float | None = None, completed: float = 0,
                 **fields: Any) -> int:
        self.total = int(total or self.total)
        self.completed = self.start_completed = self.line_completed = int(completed)
        self.info = str(fields.get("info", ""))
        self.t0 = self.t_line = time.perf_counter()
        self._refresh()
        return 0

    def advance(self, task: Any = None, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def update(self, task: Any = None, *, completed: float | None = None, advance: float | None = None,
               info: str | None = None, **_: Any) -> None:
        """Set or advance the steps done and the free text; prints a plain line when one is due."""
        if completed is not None:
            self.completed = int(completed)
        if advance:
            self.completed += int(advance)
        if info is not None:
            self.info = info
        if self.enabled:
            self._refresh()

    # ----------------------------------------------------------------------------------------- figures
    def rate(self) -> float:
        """Samples (or steps, without ``per_step``) a second since the start."""
        done = self.completed - self.start_completed
        return done * (self.per_step or 1) / max(time.perf_counter() - self.t0, 1e-9)

    def eta_s(self) -> float:
        done, left = self.completed - self.start_completed, self.total - self.completed
        if done <= 0 or self.total <= 0:
            return math.nan
        return max(left, 0) * (time.perf_counter() - self.t0) / done

    def line(self) -> str:
        """The plain progress line."""
        pct = f" ({100 * self.completed / self.total:.0f}%)" if self.total else ""
        unit = "samples/s" if self.per_step else "steps/s"
        parts = [f"{self.label} {self.completed}/{self.total or '?'}{pct}", f"{self.rate():.1f} {unit}"]
        parts += [self.info] if self.info else []
        parts += [f"elapsed {clock(time.perf_counter() - self.t0)}", f"ETA {clock(self.eta_s())}"]
        return " | ".join(parts)

    # ----------------------------------------------------------------------------------------- display
    def __enter__(self) -> StepProgress:
        if not self.enabled:
            return self
        self.parent = _live[-1] if _live else None
        if self.console is None:
            self.console = self.parent.console if self.parent is not None else stderr
        if self.parent is not None and self.parent.rich is not None:
            self.rich = self.parent.rich
        elif self.console.is_terminal:
            self.rich = _rich_bar(self.console, self.transient)
            self.rich.start()
        _live.append(self)
        self.add_task(total=self.total, completed=self.completed, info=self.info)
        return self

    def __exit__(self, exc_type: Any, *_: Any) -> None:
        if not self.enabled or self not in _live:
            return
        _live.remove(self)
        if self.rich is None:
            if exc_type is None and not self.transient and self.console is not None:
                self.console.print(self.line(), highlight=False, soft_wrap=True)
            return
        if self.parent is not None and self.parent.rich is self.rich:
            self.rich.remove_task(self.task)
        else:
            self.rich.stop()

    def _refresh(self) -> None:
        if self not in _live:
            return
        if self.rich is not None:
            fields = {"info": escape(self.info), "rate": self.rate_text()}
            if self.task is None:
                self.task = self.rich.add_task(self.label, total=self.total or None,
                                               completed=self.completed, **fields)
            self.rich.update(self.task, completed=self.completed, total=self.total or None, **fields)
            return
        now = time.perf_counter()
        due = now - self.t_line >= self.every_s and self.completed != self.line_completed
        if due and self.console is not None:
            self.t_line, self.line_completed = now, self.completed
            self.console.print(self.line(), highlight=False, soft_wrap=True)

    def rate_text(self) -> str:
        return f"{self.rate():.1f} {'samples/s' if self.per_step else 'steps/s'}" if self.completed else ""


def _rich_bar(console: Console, transient: bool) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"), TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
        TimeRemainingColumn(), console=console, transient=transient,
    )
