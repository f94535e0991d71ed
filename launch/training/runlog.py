"""``RunLog``: a run's records, one JSON object a line in ``metrics.jsonl`` and, from the same records, the
TensorBoard scalars beside it (``tensorboard --logdir runs`` shows every run's curves).

Records: ``{"kind": "train", "step", "epoch", "loss", <loss terms>, "lr", "samples_per_s"}``, ``{"kind":
"val", "step", "epoch", "partial_epoch", "val_loss", "minADE_5", ..., "elapsed_s"}`` and ``{"kind": "stop",
...}``. Each number of a ``train`` or ``val`` record becomes the scalar ``<kind>/<key>`` at its step.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from data.atomic import append_jsonl, atomic_write_text, read_jsonl
from launch import runs

NOT_SCALARS = ("kind", "step", "epoch", "partial_epoch")


class RunLog:
    """The writer's log of one run folder. Resuming at ``resume_step`` keeps the records up to that
    checkpoint (those written after it are trained again) and hides the TensorBoard events after it; a new
    run (``resume_step=None``) starts both empty."""

    def __init__(self, run_dir: str | Path, resume_step: int | None, tensorboard: bool = True) -> None:
        self.path = runs.metrics_file(run_dir)
        if resume_step is not None and self.path.exists():  # (a line cut short by a kill is dropped too)
            keep = [r for r in read_jsonl(self.path) if r.get("step", 0) <= resume_step]
            atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in keep))
        elif resume_step is None:
            atomic_write_text(self.path, "")
            for old in runs.event_files(run_dir):  # a run that stopped before its first checkpoint
                old.unlink()
        self.events = _events(Path(run_dir), resume_step) if tensorboard else None

    def write(self, record: dict[str, Any]) -> None:
        """Append ``record`` to ``metrics.jsonl`` (one write) and its numbers to the TensorBoard events.

        :raises OSError: a failed write, its ``filename`` the file that failed (the event file's errors
            surface at a later write or at :meth:`close`: TensorBoard writes from a thread)."""
        try:
            append_jsonl(self.path, record)
        except OSError as e:
            e.filename = e.filename or str(self.path)
            raise
        if self.events is not None and record.get("kind") in ("train", "val"):
            step = int(record["step"])
            with self._events_writing():
                for key, value in record.items():
                    if key not in NOT_SCALARS and _is_scalar(value):
                        self.events.add_scalar(f"{record['kind']}/{key}", float(value), step)

    def close(self) -> None:
        """Flush and close the event file (the JSON lines are written as they come)."""
        if self.events is not None:
            events, self.events = self.events, None
            with self._events_writing():
                events.close()

    @contextlib.contextmanager
    def _events_writing(self) -> Iterator[None]:
        try:
            yield
        except OSError as e:
            found = runs.event_files(self.path.parent)
            e.filename = e.filename or str(found[-1] if found else self.path.parent / runs.EVENTS_GLOB)
            raise

    @staticmethod
    def read(path: Path) -> list[dict[str, Any]]:
        """The records of a ``metrics.jsonl`` (``data.atomic.read_jsonl``)."""
        return read_jsonl(path)


def _is_scalar(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _events(run_dir: Path, resume_step: int | None) -> Any:
    """A ``SummaryWriter`` into ``run_dir``; on resume, events after ``resume_step`` are purged."""
    from torch.utils.tensorboard import SummaryWriter

    purge = None if resume_step is None else resume_step + 1
    return SummaryWriter(log_dir=str(run_dir), purge_step=purge)
