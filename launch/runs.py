"""The run folder: the files a run holds, where its evaluations go, whether its training finished, the
commands that reproduce it, and the checks a command makes before it uses a folder (``RunFolderError``).

    RUN/config.toml                  the resolved config (launch.config.save_config)
    RUN/metrics.jsonl                one JSON record a line (launch.training.runlog.RunLog)
    RUN/events.out.tfevents.*        the same records as TensorBoard scalars (train.tensorboard)
    RUN/best.pt, RUN/last.pt         checkpoints (parallel_backbones.checkpoint)
    RUN/last.prev.pt                 the last.pt before the newest one (resume falls back to it)
    RUN/eval/SPLIT[+key=value...]/   submission.json, metrics.json, summary.json (parallelnet evaluate)

This is the only module that builds a path inside a run folder; it imports nothing else of ``launch/``.
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any

from data.atomic import read_jsonl

CONFIG = "config.toml"
METRICS = "metrics.jsonl"
BEST = "best.pt"
LAST = "last.pt"
LAST_PREVIOUS = "last.prev.pt"
RUN_FILES = (CONFIG, METRICS, BEST, LAST, LAST_PREVIOUS)
EVENTS_GLOB = "events.out.tfevents.*"  # TensorBoard's file names
EVAL = "eval"
SUBMISSION, EVAL_METRICS, SUMMARY = "submission.json", "metrics.json", "summary.json"


class RunFolderError(RuntimeError):
    """A run folder that cannot be used as asked (not there, no checkpoint, already holds a run, ...); the
    message says what to run instead."""


# ------------------------------------------------------------------------------------------------ paths
def default_run_dir(config: str, root: str | Path = "runs") -> Path:
    """``ROOT/<config stem>-<YYYYmmdd-HHMMSS>``, the folder of a run started without ``--out``. Under
    torchrun every rank and every ``--max-restarts`` attempt of the job gets the same one (the first rank
    to ask picks the time, in torchrun's agent store: ``parallel_backbones.distributed.agreed_value``), so a
    restart resumes in it instead of starting over elsewhere."""
    import time

    from parallel_backbones.distributed import agreed_value, env_world_size

    stamp = time.strftime("%Y%m%d-%H%M%S")
    if env_world_size() > 1:
        stamp = agreed_value("default_run_dir", stamp)
    return Path(root) / f"{Path(config).stem}-{stamp}"



def config_file(run_dir: str | Path) -> Path:
    """``RUN/config.toml``."""
    return Path(run_dir) / CONFIG


def metrics_file(run_dir: str | Path) -> Path:
    """``RUN/metrics.jsonl``."""
    return Path(run_dir) / METRICS


def checkpoint_file(run_dir: str | Path, which: str = "best") -> Path:
    """``RUN/best.pt``, ``RUN/last.pt`` or ``RUN/<which>`` for a file name ending in ``.pt``."""
    return Path(run_dir) / (which if which.endswith(".pt") else f"{which}.pt")


def resume_checkpoints(run_dir: str | Path) -> list[Path]:
    """What a resumed run may continue from, newest first: ``RUN/last.pt``, ``RUN/last.prev.pt``."""
    return [Path(run_dir) / LAST, Path(run_dir) / LAST_PREVIOUS]


def event_files(run_dir: str | Path) -> list[Path]:
    """The TensorBoard event files in ``run_dir`` (sorted)."""
    return sorted(Path(run_dir).glob(EVENTS_GLOB))


def eval_dir(run_dir: str | Path, split: str, overrides: list[str] | None = None) -> Path:
    """Where ``evaluate`` writes a run's results for a split (``RUN/eval/SPLIT``; with inference
    overrides ``RUN/eval/SPLIT+key=value+...``, so the plain evaluation is never overwritten)."""
    name = "+".join([split, *(o.split(".", 1)[-1].replace(" ", "") for o in overrides or [])])
    return Path(run_dir) / EVAL / name


def run_of_eval_dir(out_dir: str | Path) -> Path:
    """The run folder an evaluation folder belongs to (``RUN`` of ``RUN/eval/SPLIT``; the folder itself
    when it is not inside an ``eval`` folder)."""
    out_dir = Path(out_dir)
    return out_dir.parent.parent if out_dir.parent.name == EVAL else out_dir


def summary_file(run_dir: str | Path, split: str, readout: list[str] | None = None) -> Path:
    """``RUN/eval/SPLIT[+...]/summary.json`` (whether or not it exists)."""
    return eval_dir(run_dir, split, readout) / SUMMARY


def submission_of(summary: str | Path) -> Path:
    """The ``submission.json`` beside an evaluation's ``summary.json``."""
    return Path(summary).parent / SUBMISSION


def submission_file(run_dir: str | Path, split: str, readout: list[str] | None = None) -> Path:
    """``RUN/eval/SPLIT[+...]/submission.json`` (whether or not it exists)."""
    return eval_dir(run_dir, split, readout) / SUBMISSION


def find_summary(path: str | Path, split: str | None, readout: list[str] | None = None) -> Path | None:
    """``summary.json`` of an evaluation folder, or of ``RUN/eval/<split>/`` (any split if None and one;
    with ``readout`` overrides, of ``RUN/eval/<split>+...``: :func:`eval_dir`)."""
    path = Path(path)
    if (path / SUMMARY).is_file():
        return path / SUMMARY
    if split is not None:
        p = summary_file(path, split, readout)
        return p if p.is_file() else None
    found = sorted((path / EVAL).glob(f"*/{SUMMARY}"))
    return found[0] if len(found) == 1 else None


# ---------------------------------------------------------------------------------------------- records
def records(run_dir: str | Path) -> list[dict[str, Any]]:
    """The records of ``RUN/metrics.jsonl`` (a last line cut short by a kill is not one); ``[]`` without
    the file."""
    path = metrics_file(run_dir)
    return read_jsonl(path) if path.is_file() else []


def last_validation(run_dir: str | Path) -> dict[str, float]:
    """The values of the run's last ``val`` record (without its kind, step, epoch and partial flag)."""
    last: dict[str, float] = {}
    for rec in records(run_dir):
        if rec.get("kind") == "val":
            last = {k: v for k, v in rec.items() if k not in ("kind", "step", "epoch", "partial_epoch")}
    return last


def train_wall_s(run_dir: str | Path) -> float | None:
    """Wall seconds of training and validation over every attempt (the latest ``elapsed_s`` of a ``val``
    or ``stop`` record); ``None`` without such a record."""
    times = [r["elapsed_s"] for r in records(run_dir)
             if r.get("kind") in ("val", "stop") and "elapsed_s" in r]
    return max(times) if times else None


def last_step(run_dir: str | Path) -> int | None:
    """The largest step a record names; ``None`` without records (or only step 0)."""
    return max((int(r.get("step", 0)) for r in records(run_dir)), default=0) or None


def training_finished(run_dir: str | Path, epochs: int) -> bool:
    """Whether the run's loop ended: its last epoch (of ``epochs``) was validated in full, or a ``stop``
    record (``train.patience``) ended it; a resumable stop (a preemption) did not."""
    recs = records(run_dir)
    last_epoch = [r for r in recs if r.get("kind") == "val" and not r.get("partial_epoch")
                  and r.get("epoch") == epochs - 1]
    return bool(last_epoch) or any(r.get("kind") == "stop" and not r.get("resumable") for r in recs)


# ----------------------------------------------------------------------------------------------- checks
def check_trainable(out: str | Path, resume: bool) -> None:
    """A new run needs a folder without a checkpointed run in it (no ``last.pt`` or ``last.prev.pt``; what
    a run that stopped before its first checkpoint left is replaced); ``resume`` needs one of them.

    :raises RunFolderError: naming what to pass instead."""
    last = checkpoint_file(out, "last")
    if resume:
        if not any(p.is_file() for p in resume_checkpoints(out)):
            stopped = " (the run stopped before its first checkpoint)" if metrics_file(out).exists() else ""
            raise RunFolderError(
                f"cannot resume: {last} does not exist{stopped}; start the run again without "
                "--resume (a folder without last.pt is reused)"
            )
    elif any(p.exists() for p in resume_checkpoints(out)):
        raise RunFolderError(
            f"run folder {out} already holds a run; pass --resume to continue it or choose another --out"
        )


def check_evaluable(run_dir: str | Path, which: str = "best") -> Path:
    """The checkpoint ``evaluate`` will load (``RUN/<which>.pt``).

    :raises RunFolderError: no folder, no such checkpoint or no ``config.toml``, saying what to do."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(
            f"run folder {run_dir} does not exist; train one with "
            f"`parallelnet train --config quick --out {run_dir}`"
        )
    ckpt = checkpoint_file(run_dir, which)
    if not ckpt.is_file():
        present = sorted(p.name for p in run_dir.glob("*.pt"))
        hint = (
            f"it has {', '.join(present)}: pass --checkpoint {present[0][:-3]}"
            if present
            else "train it first (or resume) with `parallelnet train ... --out "
            f"{run_dir}`; training writes best.pt and last.pt"
        )
        raise RunFolderError(f"run folder {run_dir} has no checkpoint {ckpt.name}; {hint}")
    if not config_file(run_dir).is_file():
        raise RunFolderError(
            f"run folder {run_dir} has no config.toml; it was not written by "
            "`parallelnet train` (the resolved config is needed to rebuild the model)"
        )
    return ckpt


# --------------------------------------------------------------------------------- reproducing commands
def train_command(
    run_dir: str | Path,
    config: str | None,
    overrides: list[str],
    dataroot: str | None,
    version: str | None,
    extra: list[str] | None = None,
) -> str:
    """The ``parallelnet train`` command line that writes ``run_dir`` (``config``: a preset or TOML file;
    ``None``: the folder's own ``config.toml``)."""
    parts = ["parallelnet", "train", "--config", config or str(config_file(run_dir))]
    if dataroot:
        parts += ["--dataroot", str(dataroot)]
    if version:
        parts += ["--version", version]
    parts += ["--out", str(run_dir)]
    for o in overrides:
        parts += ["--set", o]
    parts += list(extra or [])
    return " ".join(shlex.quote(p) for p in parts)


def evaluate_command(
    *,
    run: Path | None = None,
    baseline: str | None = None,
    split: str | None = None,
    dataroot: str | Path | None = None,
    version: str | None = None,
    out: Path | None = None,
    which: str = "best",
    nproc: int = 1,
    overrides: list[str] | None = None,
) -> str:
    """The ``parallelnet evaluate`` command line that reproduces an evaluation."""
    parts = ["parallelnet", "evaluate"]
    parts += ["--baseline", baseline] if baseline else ["--run", str(run)]
    if dataroot:
        parts += ["--dataroot", str(dataroot)]
    if version:
        parts += ["--version", version]
    if split:
        parts += ["--split", split]
    if which != "best":
        parts += ["--checkpoint", which]
    if nproc != 1:
        parts += ["--nproc", str(nproc)]
    for o in overrides or []:
        parts += ["--set", o]
    if out is not None:
        parts += ["--out", str(out)]
    return " ".join(shlex.quote(p) for p in parts)


def folder_evaluate_command(
    run_dir: str | Path,
    split: str | None,
    baseline: str | None = None,
    dataroot: str | None = None,
    version: str | None = None,
    readout: list[str] | None = None,
) -> str:
    """The ``parallelnet evaluate`` command line that evaluates ``run_dir`` on ``split``: the run's, or a
    physics ``baseline``'s written into ``RUN/eval/SPLIT``."""
    if baseline:
        return evaluate_command(baseline=baseline, split=split, dataroot=dataroot, version=version,
                                out=eval_dir(run_dir, str(split)))
    return evaluate_command(run=Path(run_dir), split=split, dataroot=dataroot, version=version,
                            overrides=readout)
