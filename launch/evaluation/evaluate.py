"""A prediction-challenge submission for a run (or a physics baseline), scored with the devkit.

    result = evaluate_run(Path("runs/quick"), "val")                 # RUN/eval/val/{submission,...}.json
    result = evaluate_run(Path("runs/quick"), "val", nproc=2)        # branch-parallel inference
    result = evaluate_baseline("constant_velocity", "worlds/small", "v1.0-trainval")

The model runs over the split in the agent frame (``launch.training.predict.predict_dataset``, through a
``LocalEngine`` or a ``FanInEngine`` on each of ``nproc`` spawned ranks); its trajectories are mapped to
global coordinates (``data.submission``) and written as the devkit's ``Prediction(...).serialize()`` list,
which ``python -m nuscenes.eval.prediction.compute_metrics`` scores to the same numbers. The evaluation
folder (``launch.runs.eval_dir``) holds ``submission.json``, ``metrics.json`` (the devkit's flattened
names) and ``summary.json`` (metrics, what was evaluated and how, the timing, the reproducing command),
written as one unit (docs/evaluation.md).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data.atomic import atomic_dir, atomic_path, describe_write_error
from data.nuscenes_io import default_splits
from data.physics_baselines import BASELINES, physics_predictions
from data.submission import to_global_predictions, validate_submission
from launch import runs
from launch.config import RunConfig
from launch.console import stderr
from launch.evaluation import EvaluationError
from launch.training.build import build_dataset, load_run_model, make_engine
from launch.training.predict import ModelOutputs, predict_dataset
from launch.training.timing import time_inference
from parallel_backbones.checkpoint import INFERENCE_FIELDS, read_checkpoint
from parallel_backbones.cost import model_cost
from parallel_backbones.distributed import env_world_size, init_distributed, launch, shutdown_distributed
from parallel_backbones.engine import LocalEngine, ModelLoss

# model settings an evaluation may change: how the trained weights are read out, not the weights
# (parallel_backbones.checkpoint.INFERENCE_FIELDS)
INFERENCE_OVERRIDES = tuple(f"model.{k}" for k in INFERENCE_FIELDS)


@dataclass
class EvaluationResult:
    """What one ``evaluate`` call produced."""

    out_dir: Path
    metrics: dict[str, Any]
    summary: dict[str, Any]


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


def score(predictions: list[dict[str, Any]], helper: Any) -> dict[str, Any]:
    """The devkit's ``compute_metrics`` with ``predict_2020_icra`` (lean OffRoadRate), flattened names."""
    from data.devkit_eval import score_submission

    return score_submission(predictions, helper, config_name="predict_2020_icra", lean_offroad=True)


def write_evaluation(
    out_dir: Path, predictions: list[dict[str, Any]], metrics: dict[str, Any], summary: dict[str, Any]
) -> Path:
    """Write ``submission.json``, ``metrics.json`` and ``summary.json`` into ``out_dir`` as one unit
    (``data.atomic.atomic_dir``: the folder appears, or is replaced, only when complete); a failed write
    is an ``EvaluationError`` of one line naming the folder, the error and the fix."""
    try:
        with atomic_dir(out_dir) as tmp:
            (tmp / runs.SUBMISSION).write_text(json.dumps(predictions))
            (tmp / runs.EVAL_METRICS).write_text(json.dumps(metrics, indent=2))
            (tmp / runs.SUMMARY).write_text(json.dumps(summary, indent=2))
    except OSError as e:
        raise EvaluationError(str(describe_write_error(e, out_dir, "what it held before is intact"))) from e
    return Path(out_dir)


def _open(dataroot: str | Path, version: str) -> tuple[Any, Any]:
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


def checkpoint_provenance(run_dir: Path, which: str, cfg: RunConfig) -> dict[str, Any]:
    """How the evaluated weights were chosen and what training them cost: ``selected_on`` (the split that
    chose ``best.pt``; ``None``: no choice, the latest weights), ``best_metric``, ``epoch``, ``step`` and
    ``train_wall_s`` (wall seconds of training and validation, from ``metrics.jsonl``). A ``best.pt``
    written before the choice was recorded was chosen on ``data.val_split``, whose default then was the
    reported split."""
    ckpt = read_checkpoint(runs.checkpoint_file(run_dir, which))
    extra = ckpt.get("extra") or {}
    if which == "last":
        selected = None
    elif "selected_on" in extra:
        selected = extra["selected_on"]
    else:
        selected = cfg.data.val_split or default_splits(cfg.data.version)[1]
    return {"selected_on": selected, "best_metric": extra.get("best_metric", cfg.train.best_metric),
            "epoch": ckpt.get("epoch"), "step": ckpt.get("step"), "train_wall_s": runs.train_wall_s(run_dir)}


def build_eval_dataset(
    cfg: RunConfig, dataroot: str | Path, version: str, split: str, branch_layers: list[str] | None = None
) -> Any:
    """The ``PredictionDataset`` a run's model expects (its raster settings and branch layers, or a
    rank's ``branch_layers``) for a split: the training pipeline's (``launch.training.build``)."""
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
    the predictions (``predict_dataset``) and the timing gathered on rank 0 and written to ``out_file``."""
    model, cfg = load_run_model(run_dir, which=which, overrides=overrides)
    d = cfg.dist
    placement = d.placement_for(len(cfg.model.branch_layers), env_world_size())
    env = init_distributed(d.timeout_s, device=cfg.train.device, cores=d.cores or None, backend=d.backend)
    try:
        mesh = placement.build_mesh("cuda" if env.backend == "nccl" else "cpu")
        role = placement.role_from_mesh(mesh)
        layers = [cfg.model.branch_layers[i] for i in role.branches] or [cfg.model.branch_layers[0]]
        if str(dataroot) != str(cfg.data.dataroot) or version != cfg.data.version:
            cfg.data.cache = ""
        dataset = build_eval_dataset(cfg, dataroot, version, split, branch_layers=layers)
        engine = make_engine(cfg, model, env.device, placement, mesh, train=False)
        outputs = predict_dataset(engine, dataset, batch_size, progress=True)
        label = f"{env.device} x {env.world_size} ranks ({placement.describe()})"
        timing = time_inference(engine, dataset, batch_size=100, device_label=label)
        if outputs is not None:
            _save_outputs(out_file, outputs, timing)
    finally:
        shutdown_distributed()


def _save_outputs(out_file: str, outputs: ModelOutputs, timing: Any) -> None:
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


@dataclass
class _Job:
    """A resolved ``evaluate_run``: the run's model and config, and where and what it is scored on."""

    run_dir: Path
    which: str
    model: torch.nn.Module
    cfg: RunConfig
    dataroot: str | Path
    version: str
    split: str
    out_dir: Path
    overrides: list[str]


def _resolve_run(run_dir: Path, split: str | None, dataroot: str | Path | None, version: str | None,
                 which: str, out_dir: Path | None, overrides: list[str]) -> _Job:
    check_inference_overrides(overrides)
    runs.check_evaluable(run_dir, which)
    try:
        model, cfg = load_run_model(run_dir, which=which, overrides=overrides)
    except (FileNotFoundError, ValueError) as err:  # CheckpointError and friends carry the fix
        raise EvaluationError(f"cannot load {run_dir}: {err}") from err
    if (dataroot and str(dataroot) != str(cfg.data.dataroot)) or (version and version != cfg.data.version):
        cfg.data.cache = ""  # the run's raster cache belongs to its own dataroot: rasterize this one
    dataroot = dataroot or cfg.data.dataroot
    version = version or cfg.data.version
    split = split or default_splits(version)[1]
    out_dir = Path(out_dir) if out_dir is not None else runs.eval_dir(run_dir, split, overrides)
    return _Job(run_dir, which, model, cfg, dataroot, version, split, out_dir, overrides)


def _predict(job: _Job, engine: LocalEngine, dataset: Any, nproc: int, batch_size: int, num_workers: int,
             progress: bool) -> tuple[ModelOutputs, dict[str, Any] | None]:
    """The run's predictions over the split, here or over ``nproc`` branch-parallel ranks (with their
    timing)."""
    cfg = job.cfg
    if nproc == 1:
        found = predict_dataset(engine, dataset, batch_size, num_workers, progress=progress)
        assert found is not None  # one process: the writer
        return found, None
    if cfg.model.arch != "parallelnet":
        raise EvaluationError(
            f"--nproc {nproc}: branch-parallel inference runs ParallelNet; this run is "
            f"{cfg.model.arch!r}: evaluate it with --nproc 1"
        )
    try:
        cfg.dist.placement_for(len(cfg.model.branch_layers), nproc)  # refused before any process starts
    except ValueError as err:
        raise EvaluationError(f"--nproc {nproc}: {err}") from err
    return predict_distributed(job.run_dir, job.which, nproc, job.dataroot, job.version, job.split,
                               batch_size, cfg.dist.cores or None, job.overrides)


def _devkit_command(version: str, dataroot: str | Path, out_dir: Path) -> str:
    return ("python -m nuscenes.eval.prediction.compute_metrics "
            f"--version {version} --data_root {dataroot} --submission_path {out_dir / runs.SUBMISSION}")


def _run_summary(job: _Job, outputs: ModelOutputs, n_predictions: int, metrics: dict[str, Any],
                 how: dict[str, Any], command: str | None) -> dict[str, Any]:
    """``summary.json`` of a run's evaluation (``how``: nproc, batch_size, inference_s, timing,
    timing_branch_parallel)."""
    cfg, run_dir = job.cfg, job.run_dir
    default_out = job.out_dir == runs.eval_dir(run_dir, job.split, job.overrides)
    command = command or runs.evaluate_command(
        run=run_dir, split=job.split, dataroot=job.dataroot, version=job.version, which=job.which,
        nproc=how["nproc"], out=None if default_out else job.out_dir, overrides=job.overrides,
    )
    return {
        "kind": "run",
        "run": str(run_dir),
        "checkpoint": f"{job.which}.pt",
        **checkpoint_provenance(run_dir, job.which, cfg),
        "config": str(runs.config_file(run_dir)),
        "arch": cfg.model.arch,
        "branch_layers": list(cfg.model.branch_layers),
        "num_modes": int(outputs.trajectories.shape[1]),
        "cost": model_cost(job.model, cfg.raster.image_size).to_dict(),
        "overrides": job.overrides,
        "readout": {k: getattr(cfg.model, k) for k in INFERENCE_FIELDS},
        "dataroot": str(job.dataroot),
        "version": job.version,
        "split": job.split,
        "num_predictions": n_predictions,
        "nproc": how["nproc"],
        "batch_size": how["batch_size"],
        "inference_s": how["inference_s"],
        "timing": how["timing"],
        "timing_branch_parallel": how["timing_branch_parallel"],
        "torch_threads": torch.get_num_threads(),
        "metrics": metrics,
        "command": command,
        "devkit_command": _devkit_command(job.version, job.dataroot, job.out_dir),
    }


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
    ``key=value``) to score the same weights with; their results go to ``RUN/eval/SPLIT+...``.

    :raises EvaluationError, RunFolderError: what cannot be evaluated, with the fix."""
    job = _resolve_run(Path(run_dir), split, dataroot, version, which, out_dir, list(overrides or []))
    _nusc, helper = _open(job.dataroot, job.version)
    tokens = _split_tokens(job.split, job.dataroot, job.version)
    dataset = build_eval_dataset(job.cfg, job.dataroot, job.version, job.split)
    engine = LocalEngine(job.model, ModelLoss.of(job.model, job.cfg.loss), torch.device("cpu"))
    t0 = time.perf_counter()
    outputs, parallel_timing = _predict(job, engine, dataset, nproc, batch_size, num_workers, progress)
    infer_s = time.perf_counter() - t0
    predictions = to_global_predictions(outputs.trajectories, outputs.probabilities, outputs.instance_tokens,
                                        outputs.sample_tokens, outputs.translations, outputs.rotations)
    validate_submission(predictions, helper, expected_tokens=tokens)
    if progress:
        stderr.print(f"score {len(predictions)} predictions with the devkit (predict_2020_icra)")
    metrics = score(predictions, helper)
    if progress and timing:
        stderr.print("time the model's forward pass at batch 100")
    measured = time_inference(engine, dataset, batch_size=100) if timing else None
    how = {"nproc": nproc, "batch_size": batch_size, "inference_s": infer_s,
           "timing": asdict(measured) if measured is not None else None,
           "timing_branch_parallel": parallel_timing}
    summary = _run_summary(job, outputs, len(predictions), metrics, how, command)
    return EvaluationResult(write_evaluation(job.out_dir, predictions, metrics, summary), metrics, summary)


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
    split = split or default_splits(version)[1]
    _nusc, helper = _open(dataroot, version)
    tokens = _split_tokens(split, dataroot, version)
    t0 = time.perf_counter()
    predictions = physics_predictions(name, helper, tokens)
    infer_s = time.perf_counter() - t0
    validate_submission(predictions, helper, expected_tokens=tokens)
    metrics = score(predictions, helper)
    out_dir = runs.eval_dir(Path("runs") / name, split) if out_dir is None else Path(out_dir)
    summary = {
        "kind": "baseline",
        "run": str(runs.run_of_eval_dir(out_dir)),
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
        or runs.evaluate_command(baseline=name, split=split, dataroot=dataroot, version=version, out=out_dir),
        "devkit_command": _devkit_command(version, dataroot, out_dir),
    }
    out = write_evaluation(out_dir, predictions, metrics, summary)
    return EvaluationResult(out, metrics, summary)
