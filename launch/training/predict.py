"""The one prediction path: a dataset through an ``Engine`` in order, for validation, ``evaluate`` and
``evaluate --nproc``.

    for rows, output, batch in predict_batches(engine, dataset, batch_size): ...   # on every process
    metrics = validate(engine, val_set, ModelLoss.for_validation(model, cfg.loss), batch_size)
    outputs = predict_dataset(engine, dataset, batch_size)      # ModelOutputs in dataset order (writer)

``predict_batches`` is the only loop: ``engine.eval()``, no gradients, the RNG states restored afterwards,
each process's shard of every batch (``engine.shard``); it yields the ``ModelOutput`` (fused trajectories
and logits with every branch's hypotheses) where the process holds the fusion. Validation is
:func:`validation_step` on each batch (fused outputs + hypotheses + targets -> a ``ValidationBatch``) and
:func:`validation_metrics` over the batches gathered on the writer.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from data.dataset import make_loader, ordered_batches
from data.metrics import fusion_diagnostics, mode_spread, prediction_metrics, roughness
from launch.console import StepProgress, progress_active
from parallel_backbones.checkpoint import preserved_rng
from parallel_backbones.engine import Engine, ModelLoss, ModelOutput


def predict_batches(
    engine: Engine, dataset: Dataset, batch_size: int, num_workers: int = 0, progress: str = ""
) -> Iterator[tuple[list[int], ModelOutput, dict[str, Any]]]:
    """``dataset`` in order through ``engine.predict``: ``(rows, output, batch)`` for each batch this
    process produces a fused output for (``rows``: dataset indices of ``batch``'s items). Every process of
    the job must iterate it to the end (the engine's messages pair up batch by batch). ``progress``: a
    label shows the writer's progress under it (``launch.console.StepProgress``)."""
    engine.eval()
    shards = [engine.shard(b) for b in ordered_batches(len(dataset), batch_size)]
    shards = [rows for rows in shards if rows]  # a column's share of a short last batch may be empty
    bar = StepProgress(progress, len(shards), enabled=bool(progress) and engine.is_writer,
                       per_step=batch_size)
    with preserved_rng(), torch.no_grad(), bar:
        loader = make_loader(dataset, shards, num_workers, 0, pin_memory=engine.device.type == "cuda")
        for rows, batch in zip(shards, loader, strict=True):
            output = engine.predict(batch["images"], batch["state"])
            bar.advance()
            if output is not None:
                yield rows, output, batch


# ------------------------------------------------------------------------------------------- validation
@dataclass
class ValidationBatch:
    """What one validation batch of b agents contributes: its loss sum and the metrics' inputs (CPU)."""

    loss_sum: float
    trajectories: Tensor  # [b, K, 12, 2]
    probabilities: Tensor  # [b, K], softmax of the logits
    target: Tensor  # [b, 12, 2]
    hypothesis_trajectories: Tensor | None = None  # [b, N, K_b, 12, 2], ParallelNet's branches
    hypothesis_logits: Tensor | None = None  # [b, N, K_b]


def validation_step(output: ModelOutput, target: Tensor, loss: ModelLoss) -> ValidationBatch:
    """One validation batch.

    :param output: fused trajectories [b, K, 12, 2] and logits [b, K], with the branches' hypotheses
        (``output.hypotheses``, ParallelNet) as ``engine.predict`` returns them.
    :param target: [b, 12, 2] ground truth in the agent frame.
    :param loss: the validation loss (``ModelLoss.for_validation``).
    """
    value, _ = loss(output, target)
    hyps = output.hypotheses
    return ValidationBatch(
        float(value) * len(target),
        output.trajectories.float().cpu(),
        torch.softmax(output.logits.float(), dim=-1).cpu(),
        target.float().cpu(),
        torch.stack([h.trajectories.float() for h in hyps], dim=1).cpu() if hyps else None,
        torch.stack([h.logits.float() for h in hyps], dim=1).cpu() if hyps else None,
    )


def validation_metrics(batches: list[ValidationBatch], n: int) -> dict[str, float]:
    """``val_loss`` (mean over the ``n`` samples), ``data.metrics.prediction_metrics`` over the batches,
    the top-5 modes' ``spread`` and the ``roughness`` of the output (``data.metrics``), and for a model
    with branch hypotheses ``data.metrics.fusion_diagnostics`` at k = 5 (each branch's own top 5, the
    union's top 5 and its oracle; keys ``branch{i}_*``, ``union_*``, ``fused_*``)."""
    out = {"val_loss": sum(b.loss_sum for b in batches) / max(n, 1)}
    if not batches:
        return out
    traj = torch.cat([b.trajectories for b in batches])
    probs = torch.cat([b.probabilities for b in batches])
    target = torch.cat([b.target for b in batches])
    out.update(prediction_metrics(traj, probs, target))
    out["spread"] = mode_spread(traj, probs, 5)
    out["roughness"] = roughness(traj)
    if all(b.hypothesis_trajectories is not None for b in batches):
        diag = fusion_diagnostics(
            traj, probs,
            torch.cat([b.hypothesis_trajectories for b in batches]),  # type: ignore[misc]
            torch.cat([b.hypothesis_logits for b in batches]),  # type: ignore[misc]
            target, k=5,
        )
        out.update({k: v for k, v in diag.items() if not k.startswith("fused_")})
    return out


def validate(
    engine: Engine, dataset: Dataset, loss: ModelLoss, batch_size: int, num_workers: int = 0
) -> dict[str, float] | None:
    """Validation over ``dataset`` (collective): the metrics on the writer, ``None`` elsewhere. Shows its
    progress inside a live one (the training's)."""
    label = "validate" if progress_active() else ""
    batches = predict_batches(engine, dataset, batch_size, num_workers, label)
    mine = [validation_step(out, batch["target"], loss) for _, out, batch in batches]
    parts = engine.gather(mine)
    if parts is None:
        return None
    return validation_metrics([b for part in parts for b in part], len(dataset))


# ------------------------------------------------------------------------------------------- evaluation
@dataclass
class ModelOutputs:
    """Predictions of a model over a split, in the agent frame, in dataset order."""

    trajectories: np.ndarray  # [B, K, 12, 2]
    probabilities: np.ndarray  # [B, K]
    instance_tokens: list[str] = field(default_factory=list)
    sample_tokens: list[str] = field(default_factory=list)
    translations: np.ndarray | None = None  # [B, 2]
    rotations: np.ndarray | None = None  # [B, 4]


def softmax(logits: np.ndarray) -> np.ndarray:
    """Mode probabilities of [..., K] logits (float64, numerically stable)."""
    z = logits - logits.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def predict_dataset(
    engine: Engine, dataset: Dataset, batch_size: int = 100, num_workers: int = 0, progress: bool = False
) -> ModelOutputs | None:
    """Every item of a ``PredictionDataset`` through ``engine`` (collective): agent-frame trajectories,
    softmax probabilities, tokens and poses in dataset order on the writer, ``None`` elsewhere."""
    rows, trajs, logits, inst, samp, trans, rots = [], [], [], [], [], [], []
    label = "predict" if progress else ""
    for r, out, batch in predict_batches(engine, dataset, batch_size, num_workers, label):
        rows.extend(r)
        trajs.append(out.trajectories.float().cpu().numpy())
        logits.append(out.logits.float().cpu().numpy())
        inst.extend(batch["instance_token"])
        samp.extend(batch["sample_token"])
        trans.append(np.asarray(batch["translation"], dtype=np.float64))
        rots.append(np.asarray(batch["rotation"], dtype=np.float64))
    mine = (rows, trajs, logits, inst, samp, trans, rots) if rows else None
    parts = engine.gather(mine)
    if parts is None:
        return None
    got = [p for p in parts if p is not None]
    order = np.argsort(np.concatenate([np.asarray(p[0], np.int64) for p in got]), kind="stable")

    def joined(k: int) -> np.ndarray:
        return np.concatenate([a for p in got for a in p[k]])[order]

    def names(k: int) -> list[str]:
        flat = [str(t) for p in got for t in p[k]]
        return [flat[i] for i in order]

    outputs = ModelOutputs(
        joined(1), softmax(joined(2).astype(np.float64)), names(3), names(4), joined(5), joined(6)
    )
    if len(outputs.trajectories) != len(dataset):
        raise RuntimeError(f"prediction returned {len(outputs.trajectories)} rows for {len(dataset)} samples")
    return outputs
