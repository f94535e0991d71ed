"""Training: the settings' consumers (docs/training.md). ``fit`` is the one loop, driving an ``Engine``;
``trainer`` builds a run in any layout (one process, ``--nproc N`` spawned ranks, one torchrun rank);
``build`` makes its datasets, model and engine; ``predict`` is the one prediction path; ``preemption``
turns stop signals into a stop at a step; ``gpu`` applies the ``[gpu]`` settings; ``timing`` measures
inference latency; ``runlog`` writes ``metrics.jsonl`` and the TensorBoard events."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from parallel_backbones.ranks import PREEMPTED_EXIT


class TrainError(RuntimeError):
    """A training run that cannot start or continue (with the fix in the message)."""


class Preempted(RuntimeError):
    """The run stopped at a stop signal with its state in ``last.pt`` (resumable); a rank or a command that
    ends with it exits ``exit_status`` (``PREEMPTED_EXIT``)."""

    exit_status = PREEMPTED_EXIT


@dataclass
class TrainResult:
    """What a finished ``fit`` reports: the run folder, the optimizer steps and epochs done, the best
    ``train.best_metric`` value and the last validation's values."""

    run_dir: Path
    step: int
    epoch: int
    best_value: float
    last_val: dict[str, float]
