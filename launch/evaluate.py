"""Write a prediction-challenge submission for a run (or a physics baseline); score it with the devkit.

    parallelnet evaluate --run runs/quick --split val
    parallelnet evaluate --run runs/quick --split val --nproc 2          # branch-parallel inference
    parallelnet evaluate --baseline constant_velocity --dataroot worlds/small --version v1.0-trainval

The model runs over the split in the agent frame; its trajectories are mapped to global coordinates with
the devkit's ``convert_local_coords_to_global`` and written as a JSON list of
``Prediction(...).serialize()`` (``submission.json``), which the devkit's own command line scores to the
same numbers::

    python -m nuscenes.eval.prediction.compute_metrics --version V --data_root D \
        --submission_path RUN/eval/val/submission.json

Outputs, in ``RUN/eval/<split>/`` (written to a temporary folder and renamed, so a folder that exists is
complete): ``submission.json``, ``metrics.json`` (the devkit's flattened metric names, e.g. ``MinADEK_5``,
``MissRateTopK_2_10``, ``OffRoadRate``), ``summary.json`` (metrics + what was evaluated, how, the
inference timing and the command that reproduces it).

The predictions come from ``launch.predict.predict_dataset`` (the prediction path validation uses too)
through a ``LocalEngine``, or, with ``--nproc N``, through a ``FanInEngine`` on each of N spawned ranks;
the submission format lives in ``data.submission``, the physics baselines in ``data.physics_baselines``,
the timing in ``launch.timing``.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from data.atomic import atomic_dir, atomic_path, read_jsonl
from data.nuscenes_io import default_splits
from data.physics_baselines import BASELINES, physics_predictions
from data.submission import SubmissionError, to_global_predictions, validate_submission
from launch.predict import ModelOutputs, predict_dataset
from launch.timing import time_inference
from launch.trainer import build_dataset, load_run_model
from parallel_backbones.checkpoint import INFERENCE_FIELDS, read_checkpoint
from parallel_backbones.cost import model_cost
from parallel_backbones.distributed import env_world_size, init_distributed, launch, shutdown_distributed
from parallel_backbones.engine import LocalEngine, ModelLoss
from parallel_backbones.runner import FanInEngine

console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors: one unbroken line, on stderr

# The paper's table layout: (column header, devkit flattened name).
PAPER_COLUMNS: tuple[tuple[str, str], ...] = (
    ("minADE5", "MinADEK_5"),
    ("minADE10", "MinADEK_10"),
    ("MissRateTop5", "MissRateTopK_2_5"),
    ("MissRateTop10", "MissRateTopK_2_10"),
    ("minFDE1", "MinFDEK_1"),
    ("offRoadRate", "OffRoadRate"),
)


class EvaluationError(RuntimeError):
    """Evaluation cannot start (missing checkpoint, unknown split, ...); the message says the fix."""


# --------------------------------------------------------------------------------------------------
# Scoring, tables and the evaluation folder
# --------------------------------------------------------------------------------------------------


def scalar_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """Flattened devkit metrics with one-element lists (``OffRoadRate``) unwrapped to floats."""
    out = {}
    for key, value in metrics.items():
        if isinstance(value, (list, tuple)):
            value = value[0] if len(value) == 1 else float("nan")
        out[key] = float(value)
    return out


def score(predictions: list[dict[str, Any]], helper: Any) -> dict[str, Any]:
    """The devkit's ``compute_metrics`` with ``predict_2020_icra`` (lean OffRoadRate), flattened names."""
    from data.devkit_eval import score_submission

    return score_submission(predictions, helper, config_name="predict_2020_icra", lean_offroad=True)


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


def write_evaluation(
    out_dir: Path, predictions: list[dict[str, Any]], metrics: dict[str, Any], summary: dict[str, Any]
) -> Path:
    """Write ``submission.json``, ``metrics.json`` and ``summary.json`` into ``out_dir`` as one unit
    (``data.atomic.atomic_dir``: the folder appears, or is replaced, only when complete)."""
    with atomic_dir(out_dir) as tmp:
        (tmp / "submission.json").write_text(json.dumps(predictions))
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2))
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
    return Path(out_dir)


def eval_dir(run_dir: Path, split: str, overrides: list[str] | None = None) -> Path:
    """Where ``evaluate`` writes a run's results for a split (``RUN/eval/SPLIT``; with inference
    overrides ``RUN/eval/SPLIT+key=value+...``, so the plain evaluation is never overwritten)."""
    name = "+".join([split, *(o.split(".", 1)[-1].replace(" ", "") for o in overrides or [])])
    return Path(run_dir) / "eval" / name


# model settings an evaluation may change: how the trained weights are read out, not the weights
# (parallel_backbones.checkpoint.INFERENCE_FIELDS)
INFERENCE_OVERRIDES = tuple(f"model.{k}" for k in INFERENCE_FIELDS)


def check_inference_overrides(overrides: list[str]) -> None:
    """Refuse an ``evaluate --set`` that would change the trained model rather than its readout."""
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if "=" not in o or key not in INFERENCE_OVERRIDES:
            raise EvaluationError(
                f"--set {o!r}: evaluation can change only the readout settings "
                f"{', '.join(INFERENCE_OVERRIDES)} (as KEY=VALUE); other settings change the trained "
                "model: train a run with them"
            )

# --------------------------------------------------------------------------------------------------
# Wiring
# --------------------------------------------------------------------------------------------------


def _open(dataroot: str | Path, version: str):
    from data.nuscenes_io import DatarootError, open_nuscenes

    try:
        return open_nuscenes(dataroot, version)
    except DatarootError as err:
        raise EvaluationError(str(err)) from err


def _split_tokens(split: str, dataroot: str | Path, version: str) -> list[str]:
    from data.nuscenes_io import split_tokens

    try:
        tokens = split_tokens(split, dataroot)
    except (ValueError, KeyError, FileNotFoundError) as err:
        raise EvaluationError(
            f"split {split!r} cannot be evaluated on {dataroot} ({version}): {err}"
        ) from err
    if not tokens:
        raise EvaluationError(
            f"split {split!r} has no challenge agents in {dataroot}; "
            "pick one of the splits the dataroot has (mini_val for v1.0-mini, "
            "val otherwise)"
        )
    return tokens


def _default_split(version: str) -> str:
    return default_splits(version)[1]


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


def check_run_dir(run_dir: Path, which: str = "best") -> Path:
    """The checkpoint ``evaluate`` will load, or an :class:`EvaluationError` that says what to do."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise EvaluationError(
            f"run folder {run_dir} does not exist; train one with "
            f"`parallelnet train --config quick --out {run_dir}`"
        )
    ckpt = run_dir / f"{which}.pt"
    if not ckpt.is_file():
        present = sorted(p.name for p in run_dir.glob("*.pt"))
        hint = (
            f"it has {', '.join(present)}: pass --checkpoint {present[0][:-3]}"
            if present
            else "train it first (or resume) with `parallelnet train ... --out "
            f"{run_dir}`; training writes best.pt and last.pt"
        )
        raise EvaluationError(f"run folder {run_dir} has no checkpoint {ckpt.name}; {hint}")
    if not (run_dir / "config.toml").is_file():
        raise EvaluationError(
            f"run folder {run_dir} has no config.toml; it was not written by "
            "`parallelnet train` (the resolved config is needed to rebuild the model)"
        )
    return ckpt



def checkpoint_provenance(run_dir: Path, which: str, cfg: Any) -> dict[str, Any]:
    """How the evaluated weights were chosen and what training them cost: ``selected_on`` (the split that
    chose ``best.pt``; ``None``: no choice, the latest weights), ``best_metric``, ``epoch``, ``step`` and
    ``train_wall_s`` (wall seconds of training and validation, from ``metrics.jsonl``). A ``best.pt``
    written before the choice was recorded was chosen on ``data.val_split``, whose default then was the
    reported split."""
    ckpt = read_checkpoint(run_dir / f"{which}.pt")
    extra = ckpt.get("extra") or {}
    if which == "last":
        selected = None
    elif "selected_on" in extra:
        selected = extra["selected_on"]
    else:
        selected = cfg.data.val_split or default_splits(cfg.data.version)[1]
    wall = None
    log = run_dir / "metrics.jsonl"
    if log.is_file():
        times = [r["elapsed_s"] for r in read_jsonl(log)
                 if r.get("kind") in ("val", "stop") and "elapsed_s" in r]
        wall = max(times) if times else None
    return {"selected_on": selected, "best_metric": extra.get("best_metric", cfg.train.best_metric),
            "epoch": ckpt.get("epoch"), "step": ckpt.get("step"), "train_wall_s": wall}


def build_eval_dataset(
    cfg: Any, dataroot: str | Path, version: str, split: str, branch_layers: list[str] | None = None
) -> Any:
    """The ``PredictionDataset`` a run's model expects (its raster settings and branch layers, or a
    rank's ``branch_layers``) for a split: the training pipeline's (``launch.trainer.build_dataset``)."""
    return build_dataset(cfg, split, dataroot=dataroot, version=version, branch_layers=branch_layers)


def predict_distributed(
    run_dir: Path, which: str, nproc: int, dataroot: str | Path, version: str, split: str, batch_size: int,
    cores: int | None = None, overrides: list[str] | None = None,
) -> tuple[ModelOutputs, dict[str, Any] | None]:
    """Branch-parallel inference of a run over ``nproc`` spawned ranks (the runner's placement, each rank
    rasterizing only the layers of its own branches; :func:`_infer_rank`). -> the outputs in dataset order
    and the branch-parallel batch-100 timing measured over the ranks."""
    with tempfile.TemporaryDirectory(prefix="parallelnet-infer-") as tmp:
        out_file = Path(tmp) / "outputs.npz"
        args = (str(run_dir), which, str(dataroot), version, split, batch_size, str(out_file),
                list(overrides or []))
        launch(_infer_rank, nproc, args, cores=cores)
        with np.load(out_file, allow_pickle=False) as z:
            outputs = ModelOutputs(
                z["trajectories"],
                z["probabilities"],
                [str(t) for t in z["instance_tokens"]],
                [str(t) for t in z["sample_tokens"]],
                z["translations"],
                z["rotations"],
            )
            timing = json.loads(str(z["timing"]))
    return outputs, timing


def _infer_rank(
    run_dir: str, which: str, dataroot: str, version: str, split: str, batch_size: int, out_file: str,
    overrides: list[str] | None = None,
) -> None:
    """One rank of branch-parallel inference: this rank's branches, the fusion on the fusion ranks,
    the predictions (``launch.predict.predict_dataset``) and the timing gathered on rank 0 and written to
    ``out_file``."""
    model, cfg = load_run_model(run_dir, which=which, overrides=overrides)
    d = cfg.dist
    placement = d.placement_for(len(cfg.model.branch_layers), env_world_size())
    env = init_distributed(d.timeout_s, device="cpu" if d.backend == "gloo" else None, cores=d.cores or None)
    try:
        mesh = placement.build_mesh(env.device.type)
        role = placement.role_from_mesh(mesh)
        layers = [cfg.model.branch_layers[i] for i in role.branches] or [cfg.model.branch_layers[0]]
        if str(dataroot) != str(cfg.data.dataroot) or version != cfg.data.version:
            cfg.data.cache = ""
        dataset = build_eval_dataset(cfg, dataroot, version, split, branch_layers=layers)
        dp_group = mesh["dp"].get_group() if placement.dp > 1 else None
        engine = FanInEngine(model, placement, role, None, env.device, d.micro_batches, dp_group=dp_group)
        outputs = predict_dataset(engine, dataset, batch_size)
        label = f"{env.device} x {env.world_size} ranks ({placement.describe()})"
        timing = time_inference(engine, dataset, batch_size=100, device_label=label)
        if outputs is not None:
            with atomic_path(out_file, suffix=".npz") as tmp:
                np.savez(
                    tmp,
                    trajectories=outputs.trajectories,
                    probabilities=outputs.probabilities,
                    instance_tokens=np.array(outputs.instance_tokens),
                    sample_tokens=np.array(outputs.sample_tokens),
                    translations=outputs.translations,
                    rotations=outputs.rotations,
                    timing=np.array(json.dumps(asdict(timing) if timing is not None else None)),
                )
    finally:
        shutdown_distributed()


@dataclass
class EvaluationResult:
    """What one ``evaluate`` call produced."""

    out_dir: Path
    metrics: dict[str, Any]
    summary: dict[str, Any]


def evaluate_run(
    run_dir: Path,
    split: str | None = None,
    dataroot: str | Path | None = None,
    version: str | None = None,
    which: str = "best",
    nproc: int = 1,
    batch_size: int = 100,
    num_workers: int = 0,
    out_dir: Path | None = None,
    timing: bool = True,
    command: str | None = None,
    progress: bool = True,
    overrides: list[str] | None = None,
) -> EvaluationResult:
    """Predict a split with a trained run (in this process, or branch-parallel over ``nproc`` ranks), write
    the submission, score it with the devkit. ``overrides``: readout settings (``INFERENCE_OVERRIDES``,
    ``key=value``) to score the same weights with; their results go to ``RUN/eval/SPLIT+...``."""
    run_dir = Path(run_dir)
    overrides = list(overrides or [])
    check_inference_overrides(overrides)
    check_run_dir(run_dir, which)
    try:
        model, cfg = load_run_model(run_dir, which=which, overrides=overrides)
    except (FileNotFoundError, ValueError) as err:  # CheckpointError and friends carry the fix
        raise EvaluationError(f"cannot load {run_dir}: {err}") from err
    if (dataroot and str(dataroot) != str(cfg.data.dataroot)) or (version and version != cfg.data.version):
        cfg.data.cache = ""  # the run's raster cache belongs to its own dataroot: rasterize this one
    dataroot = dataroot or cfg.data.dataroot
    version = version or cfg.data.version
    split = split or _default_split(version)
    out_dir = Path(out_dir) if out_dir is not None else eval_dir(run_dir, split, overrides)
    _nusc, helper = _open(dataroot, version)
    tokens = _split_tokens(split, dataroot, version)
    dataset = build_eval_dataset(cfg, dataroot, version, split)
    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), torch.device("cpu"))
    t0 = time.perf_counter()
    parallel_timing = None
    if nproc > 1:
        if cfg.model.arch != "parallelnet":
            raise EvaluationError(
                f"--nproc {nproc}: branch-parallel inference runs ParallelNet; this run is "
                f"{cfg.model.arch!r}: evaluate it with --nproc 1"
            )
        try:
            cfg.dist.placement_for(len(cfg.model.branch_layers), nproc)  # refused before any process starts
        except ValueError as err:
            raise EvaluationError(f"--nproc {nproc}: {err}") from err
        outputs, parallel_timing = predict_distributed(
            run_dir, which, nproc, dataroot, version, split, batch_size, cfg.dist.cores or None, overrides
        )
    else:
        found = predict_dataset(engine, dataset, batch_size, num_workers, progress=progress)
        assert found is not None  # one process: the writer
        outputs = found
    infer_s = time.perf_counter() - t0
    predictions = to_global_predictions(
        outputs.trajectories,
        outputs.probabilities,
        outputs.instance_tokens,
        outputs.sample_tokens,
        outputs.translations,
        outputs.rotations,
    )
    validate_submission(predictions, helper, expected_tokens=tokens)
    metrics = score(predictions, helper)
    timing_info = None
    if timing:
        measured = time_inference(engine, dataset, batch_size=100)
        timing_info = asdict(measured) if measured is not None else None
    summary = {
        "kind": "run",
        "run": str(run_dir),
        "checkpoint": f"{which}.pt",
        **checkpoint_provenance(run_dir, which, cfg),
        "config": str(run_dir / "config.toml"),
        "arch": cfg.model.arch,
        "branch_layers": list(cfg.model.branch_layers),
        "num_modes": int(outputs.trajectories.shape[1]),
        "cost": model_cost(model, cfg.raster.image_size).to_dict(),
        "overrides": overrides,
        "readout": {k: getattr(cfg.model, k) for k in INFERENCE_FIELDS},
        "dataroot": str(dataroot),
        "version": version,
        "split": split,
        "num_predictions": len(predictions),
        "nproc": nproc,
        "batch_size": batch_size,
        "inference_s": infer_s,
        "timing": timing_info,
        "timing_branch_parallel": parallel_timing,
        "torch_threads": torch.get_num_threads(),
        "metrics": metrics,
        "command": command
        or evaluate_command(
            run=run_dir,
            split=split,
            dataroot=dataroot,
            version=version,
            which=which,
            nproc=nproc,
            out=None if out_dir == eval_dir(run_dir, split, overrides) else out_dir,
            overrides=overrides,
        ),
        "devkit_command": (
            "python -m nuscenes.eval.prediction.compute_metrics "
            f"--version {version} --data_root {dataroot} --submission_path "
            f"{out_dir / 'submission.json'}"
        ),
    }
    out = write_evaluation(out_dir, predictions, metrics, summary)
    return EvaluationResult(out, metrics, summary)


def evaluate_baseline(
    name: str,
    dataroot: str | Path,
    version: str,
    split: str | None = None,
    out_dir: Path | None = None,
    command: str | None = None,
) -> EvaluationResult:
    """Score the devkit's ``ConstantVelocityHeading`` / ``PhysicsOracle`` on a split (no run needed)."""
    if name not in BASELINES:
        raise EvaluationError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
    split = split or _default_split(version)
    _nusc, helper = _open(dataroot, version)
    tokens = _split_tokens(split, dataroot, version)
    t0 = time.perf_counter()
    predictions = physics_predictions(name, helper, tokens)
    infer_s = time.perf_counter() - t0
    validate_submission(predictions, helper, expected_tokens=tokens)
    metrics = score(predictions, helper)
    out_dir = eval_dir(Path("runs") / name, split) if out_dir is None else Path(out_dir)
    run_dir = out_dir.parent.parent if out_dir.parent.name == "eval" else out_dir
    summary = {
        "kind": "baseline",
        "run": str(run_dir),
        "arch": name,
        "config": None,
        "checkpoint": None,
        "branch_layers": [],
        "num_modes": 1,
        "dataroot": str(dataroot),
        "version": version,
        "split": split,
        "num_predictions": len(predictions),
        "inference_s": infer_s,
        "timing": None,
        "metrics": metrics,
        "command": command
        or evaluate_command(baseline=name, split=split, dataroot=dataroot, version=version, out=out_dir),
        "devkit_command": (
            "python -m nuscenes.eval.prediction.compute_metrics "
            f"--version {version} --data_root {dataroot} --submission_path "
            f"{out_dir / 'submission.json'}"
        ),
    }
    out = write_evaluation(out_dir, predictions, metrics, summary)
    return EvaluationResult(out, metrics, summary)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet evaluate`` options."""
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--run", type=Path, help="run folder written by `parallelnet train` (config.toml, best.pt)"
    )
    what.add_argument(
        "--baseline",
        choices=BASELINES,
        help="score the devkit's physics model instead of a run (needs --dataroot/--version)",
    )
    parser.add_argument(
        "--split", default=None, help="challenge split to predict (default: mini_val for v1.0-mini, else val)"
    )
    parser.add_argument("--dataroot", default=None, help="nuScenes dataroot (default: the run's)")
    parser.add_argument(
        "--version", default=None, help="nuScenes version, e.g. v1.0-trainval (default: the run's)"
    )
    parser.add_argument(
        "--checkpoint", default="best", choices=("best", "last"), help="which checkpoint to load"
    )
    parser.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="processes for branch-parallel inference (parallel_backbones.runner); 1 = in-process",
    )
    parser.add_argument("--batch-size", type=int, default=100, help="inference batch size")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader workers for rasterization")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="folder for submission.json, metrics.json, summary.json "
        "(default: RUN/eval/SPLIT; for --baseline: runs/BASELINE/eval/SPLIT)",
    )
    parser.add_argument("--no-timing", action="store_true", help="skip the batch-100 inference timing")
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="score the run's weights with another readout (repeat): only "
        + ", ".join(INFERENCE_OVERRIDES) + "; results go to RUN/eval/SPLIT+KEY=VALUE unless --out",
    )


def _fail(err: BaseException) -> int:
    from rich.markup import escape

    err_console.print(f"[bold red]evaluate:[/] {escape(' '.join(str(err).split()))}", highlight=False)
    return 2


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet evaluate``: 0 when scored, 2 with a one-line error (on stderr)."""
    from parallel_backbones.distributed import DistributedRunError

    try:
        for flag, value, low in (("--batch-size", args.batch_size, 1), ("--workers", args.workers, 0),
                                 ("--nproc", args.nproc, 1)):
            if value < low:
                raise EvaluationError(f"{flag} must be >= {low}; got {value}")
        if args.baseline:
            if not (args.dataroot and args.version):
                raise EvaluationError(
                    "--baseline needs --dataroot and --version (there is no run to read them from)"
                )
            result = evaluate_baseline(args.baseline, args.dataroot, args.version, args.split, args.out)
            label = args.baseline
        else:
            result = evaluate_run(
                args.run,
                args.split,
                args.dataroot,
                args.version,
                which=args.checkpoint,
                nproc=args.nproc,
                batch_size=args.batch_size,
                num_workers=args.workers,
                out_dir=args.out,
                timing=not args.no_timing,
                overrides=args.set,
            )
            label = str(args.run)
    except DistributedRunError as err:  # a rank's error with its fix, as one process would print it
        cause = err.cause if isinstance(err.cause, (ValueError, LookupError, FileNotFoundError)) else err
        return _fail(cause)
    except (EvaluationError, SubmissionError, ValueError, LookupError, FileNotFoundError) as err:
        return _fail(err)  # CacheError, DatarootError, CheckpointError and friends carry the fix
    s = result.summary
    title = f"{s['split']} of {s['dataroot']} ({s['version']}), {s['num_predictions']} agents"
    console.print(metrics_table({label: result.metrics}, title))
    console.print(full_metrics_table(result.metrics, "all devkit metrics (predict_2020_icra)"))
    if s.get("timing"):
        t = s["timing"]
        console.print(
            f"inference: {t['ms_per_scene']:.2f} ms/scene at batch {t['batch_size']} "
            f"(median of {t['repeats']}, range {t['spread_ms_per_scene'][0]:.2f}-"
            f"{t['spread_ms_per_scene'][1]:.2f}; model forward only, {t['device']}, "
            f"{t['threads']} threads; the paper: 5.4 ms on a V100)"
        )
    if s.get("timing_branch_parallel"):
        t = s["timing_branch_parallel"]
        console.print(
            f"branch-parallel inference: {t['ms_per_scene']:.2f} ms/scene at batch "
            f"{t['batch_size']} ({t['device']}, {t['threads']} thread(s) a rank)"
        )
    console.print(f"wrote {result.out_dir}/{{submission,metrics,summary}}.json")
    console.print(f"devkit check: {s['devkit_command']}")
    return 0
