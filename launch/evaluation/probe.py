"""Retrain a ParallelNet run's fusion alone on its frozen branches, scored every epoch (``parallelnet
probe``; what it tells is in docs/model.md, "Is the fusion under-trained").

    result = probe_fusion("runs/study/parallelnet-s0", ProbeConfig(init="fresh", seeds=[0, 1]))

The run's branches (``best.pt``, eval mode) run once over the training split and the probe split
(``ProbeConfig.train_split`` / ``split``, default the run's ``data.train_split`` / ``data.val_split``); their
hypotheses (trajectories [S, N, K_b, 12, 2], logits [S, N, K_b]) and pooled features [S, N, D] stay in
memory. The run's fusion (``init="checkpoint"``) or the same architecture re-initialised (``"fresh"``,
optionally with other ``FRESH_FUSION_KEYS``) is trained on them alone with Adam, the run's fused loss
(``fusion.losses.total_loss``, or with ``loss.*`` overrides) and no auxiliary term. Epoch 0 is the run as
trained; after every epoch the probe split is scored: ``probe_loss``, minADE_5/10 and MissRate_5/10 under
the run's readout (or a readout override), and the union oracle of the N x K_b hypotheses. Nothing is
written to the run folder.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.table import Table
from torch import Tensor, nn

from data.metrics import prediction_metrics
from fusion.losses import total_loss
from launch import runs
from launch.config import RunConfig, load_config
from launch.console import stdout
from launch.training.build import build_dataset, load_run_model
from parallel_backbones.branch import BranchOutput
from parallel_backbones.checkpoint import INFERENCE_FIELDS
from parallel_backbones.model import build_fusion

INITS = ("checkpoint", "fresh")
FRESH_FUSION_KEYS = tuple(f"model.fusion_{k}" for k in ("decoder", "dim", "heads", "layers", "inducing",
                                                       "use_feature", "layer_norm"))
METRICS = ("minADE_5", "minADE_10", "MissRate_5", "MissRate_10")


class ProbeError(RuntimeError):
    """The probe cannot run (not a ParallelNet run, bad option); the message names the fix."""


@dataclass
class ProbeConfig:
    """What ``probe_fusion`` trains and scores (see the module docstring); ``validate`` raises
    ``ProbeError``."""

    init: str = "checkpoint"  # checkpoint | fresh
    epochs: int = 10
    lr: float = 1e-3
    batch_size: int = 32
    seeds: list[int] = field(default_factory=lambda: [0])  # one fusion trained per seed
    train_split: str = ""  # "" -> the run's data.train_split
    split: str = ""  # "" -> the run's data.val_split (its selection split)
    max_train_samples: int = 0  # > 0: the first rows only
    device: str = "cpu"

    def validate(self) -> None:
        if self.init not in INITS:
            raise ProbeError(f"--init {self.init!r} is not valid; choose one of {list(INITS)}")
        if self.epochs < 0:
            raise ProbeError(f"--epochs {self.epochs} must be >= 0 (0 scores the run as trained)")
        if self.batch_size < 2:
            raise ProbeError(f"--batch-size {self.batch_size} must be >= 2")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ProbeError(f"--lr {self.lr} must be a positive number")
        if not self.seeds:
            raise ProbeError("give at least one --seed")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ProbeError(f"--device {self.device}: no CUDA device is visible here; use --device cpu")
        if self.max_train_samples < 0:
            raise ProbeError(f"--max-train-samples {self.max_train_samples} must be >= 0 (0: every sample)")


@dataclass
class FrozenOutputs:
    """One split's frozen branch outputs: traj [S, N, K_b, T, 2], logits [S, N, K_b], feature [S, N, D],
    target [S, T, 2]."""

    traj: Tensor
    logits: Tensor
    feature: Tensor
    target: Tensor

    def __len__(self) -> int:
        return len(self.target)

    def hypotheses(self, rows: Tensor, device: torch.device) -> list[BranchOutput]:
        """The N branches' outputs of ``rows``, as the fusion takes them."""
        return [BranchOutput(self.traj[rows, b].to(device), self.logits[rows, b].to(device),
                             self.feature[rows, b].to(device)) for b in range(self.traj.shape[1])]


@torch.no_grad()
def frozen_outputs(model: nn.Module, dataset: Any, device: torch.device, batch_size: int = 128,
                   max_samples: int = 0) -> FrozenOutputs:
    """Every item of ``dataset`` (or the first ``max_samples``) through the branches of ``model`` (eval)."""
    from torch.utils.data import DataLoader, Subset

    if max_samples:
        dataset = Subset(dataset, range(min(max_samples, len(dataset))))
    model.eval()
    parts: dict[str, list[Tensor]] = {"traj": [], "logits": [], "feature": [], "target": []}
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
        _, _, hyps = model.forward_with_hypotheses(batch["images"].to(device), batch["state"].to(device))
        parts["traj"].append(torch.stack([h.trajectories.float().cpu() for h in hyps], 1))
        parts["logits"].append(torch.stack([h.logits.float().cpu() for h in hyps], 1))
        parts["feature"].append(torch.stack([h.feature.float().cpu() for h in hyps], 1))
        parts["target"].append(batch["target"].float())
    return FrozenOutputs(**{k: torch.cat(v) for k, v in parts.items()})


def score_split(fusion: nn.Module, data: FrozenOutputs, loss_cfg: Any, device: torch.device,
                batch_size: int = 256) -> dict[str, float]:
    """The fusion on a frozen split: ``probe_loss`` (the fused loss, training-mode output) and the
    eval-mode output's minADE_5/10, MissRate_5/10 (agent frame, ``data.metrics``)."""
    trajs, logits, loss_sum = [], [], 0.0
    with torch.no_grad():
        for i in range(0, len(data), batch_size):
            rows = torch.arange(i, min(i + batch_size, len(data)))
            hyps = data.hypotheses(rows, device)
            target = data.target[rows].to(device)
            fusion.train()  # the loss's view (select: every hypothesis); no dropout or BatchNorm in it
            loss, _ = total_loss(fusion(hyps), None, target, loss_cfg)
            loss_sum += float(loss) * len(rows)
            fusion.eval()
            t, lg = fusion(hyps)
            trajs.append(t.float().cpu())
            logits.append(lg.float().cpu())
    m = prediction_metrics(torch.cat(trajs), torch.cat(logits), data.target)
    return {"probe_loss": loss_sum / len(data), **{k: m[k] for k in METRICS}}


def union_oracle(data: FrozenOutputs) -> float:
    """The best of all N x K_b hypotheses, mean over samples: ``fusion_diagnostics``' union_oracle_minADE
    (``prediction_metrics`` with k = N x K_b; what the inputs contain)."""
    flat = data.traj.flatten(1, 2)  # [S, M, T, 2]
    m = flat.shape[1]
    return prediction_metrics(flat, torch.zeros(flat.shape[:2]), data.target, (m,))[f"minADE_{m}"]


def split_probe_overrides(overrides: list[str], init: str) -> tuple[list[str], list[str]]:
    """``probe --set`` items as (readout and ``loss.*`` settings, fusion-architecture settings).

    The branches are the run's; the loss the probe trains with may differ; a ``--init fresh`` fusion may
    also have another architecture (``FRESH_FUSION_KEYS``). Anything else is refused."""
    from launch.evaluation.evaluate import INFERENCE_OVERRIDES

    run, fusion = [], []
    for o in overrides:
        key = o.split("=", 1)[0].strip()
        if "=" in o and (key in INFERENCE_OVERRIDES or key.startswith("loss.")):
            run.append(o)
        elif "=" in o and key in FRESH_FUSION_KEYS:
            if init != "fresh":
                raise ProbeError(f"--set {o!r} changes the fusion's architecture, which the run's trained "
                                 "fusion cannot have: add --init fresh")
            fusion.append(o)
        else:
            raise ProbeError(f"--set {o!r}: the probe can change only the readout settings "
                             f"{', '.join(INFERENCE_OVERRIDES)}, the loss it trains with "
                             "(loss.KEY=VALUE) and, with --init fresh, the fusion's "
                             f"{', '.join(FRESH_FUSION_KEYS)}; the branches are the run's")
    return run, fusion


def probe_fusion(run_dir: str | Path, cfg: ProbeConfig, overrides: list[str] | None = None,
                 progress: bool = True) -> dict[str, Any]:
    """Train the run's fusion alone on its frozen branches, once per seed (see the module docstring).

    The branches run once; each seed trains its own copy of the fusion. Returns ``{"run", "config",
    "overrides", "readout", "fusion" (the trained fusion's settings), "loss", "train_samples",
    "split_samples", "union_oracle", "seeds": [{"seed", "epochs": [{"epoch", "train_loss" (None at
    epoch 0), "train_cls", "train_reg" (its classification and regression terms; with the select fusion
    the regression term is fixed by the frozen hypotheses), "probe_loss", "minADE_5", ...}]}]}``.

    :raises ProbeError: a bad option, or a run without branches and a fusion.
    """
    cfg.validate()
    overrides = list(overrides or [])
    run_overrides, fusion_overrides = split_probe_overrides(overrides, cfg.init)
    model, run_cfg = load_run_model(run_dir, overrides=run_overrides)
    if not hasattr(model, "forward_with_hypotheses"):
        raise ProbeError(f"{run_dir} is a {run_cfg.model.arch} run: the probe retrains ParallelNet's fusion, "
                         "and only ParallelNet has branches and a fusion")
    fusion_cfg = run_cfg.model  # the architecture of the fusion the probe trains
    if fusion_overrides:
        fusion_cfg = load_config(str(runs.config_file(run_dir)), overrides).model
    device = torch.device(cfg.device)
    model = model.to(device)
    run_train, run_val = run_cfg.data.splits()
    train_split, split = cfg.train_split or run_train, cfg.split or run_val
    train = _frozen_split(model, run_cfg, train_split, device, cfg.max_train_samples, progress)
    probe = _frozen_split(model, run_cfg, split, device, 0, progress)
    seeds = [{"seed": seed, "epochs": _train_fusion(model, fusion_cfg, run_cfg, cfg, seed, train, probe,
                                                    device, progress)} for seed in cfg.seeds]
    return {
        "run": str(run_dir), "config": asdict(cfg) | {"train_split": train_split, "split": split},
        "overrides": overrides, "readout": {k: getattr(fusion_cfg, k) for k in INFERENCE_FIELDS},
        "fusion": {k: v for k, v in asdict(fusion_cfg).items() if k.startswith("fusion_")},
        "loss": asdict(run_cfg.loss), "train_samples": len(train), "split_samples": len(probe),
        "union_oracle": union_oracle(probe), "seeds": seeds,
    }


def _frozen_split(model: nn.Module, run_cfg: RunConfig, split: str, device: torch.device, limit: int,
                  progress: bool) -> FrozenOutputs:
    if progress:
        stdout.print(f"[dim]branches over {split} ...[/dim]")
    return frozen_outputs(model, build_dataset(run_cfg, split), device, max_samples=limit)


def _train_fusion(model: nn.Module, fusion_cfg: Any, run_cfg: RunConfig, cfg: ProbeConfig, seed: int,
                  train: FrozenOutputs, probe: FrozenOutputs, device: torch.device,
                  progress: bool) -> list[dict[str, Any]]:
    """One seed: a fusion trained ``cfg.epochs`` epochs on ``train``; -> its record of every epoch."""
    loss_cfg, score_cfg = run_cfg.loss, dataclasses.replace(run_cfg.loss, fallback="closest")
    torch.manual_seed(seed)  # fresh weights and the loss.fallback = "random" draws
    if cfg.init == "checkpoint":
        fusion = copy.deepcopy(model.fusion)
    else:
        fusion = build_fusion(fusion_cfg, model.branches[0].feature_dim).to(device)
    opt = torch.optim.Adam(fusion.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(seed)
    records = [{"epoch": 0, "train_loss": None, **score_split(fusion, probe, score_cfg, device)}]
    if progress:
        stdout.print(f"seed {seed} " + _row(records[-1]))
    for epoch in range(1, cfg.epochs + 1):
        sums = _fusion_epoch(fusion, opt, train, loss_cfg, cfg.batch_size, generator, device)
        records.append({"epoch": epoch, "train_loss": sums["loss"], "train_cls": sums["fused_cls"],
                        "train_reg": sums["fused_reg"], **score_split(fusion, probe, score_cfg, device)})
        if progress:
            stdout.print(f"seed {seed} " + _row(records[-1]))
    return records


def _fusion_epoch(fusion: nn.Module, opt: torch.optim.Optimizer, train: FrozenOutputs, loss_cfg: Any,
                  batch_size: int, generator: torch.Generator, device: torch.device) -> dict[str, float]:
    """One pass over ``train`` in a seeded order; -> the mean loss and its fused terms."""
    fusion.train()
    order = torch.randperm(len(train), generator=generator)
    sums = {"loss": 0.0, "fused_cls": 0.0, "fused_reg": 0.0}
    for i in range(0, len(order), batch_size):
        rows = order[i:i + batch_size]
        loss, terms = total_loss(fusion(train.hypotheses(rows, device)), None,
                                 train.target[rows].to(device), loss_cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for k in sums:
            sums[k] += float(terms[k]) * len(rows)
    return {k: v / len(order) for k, v in sums.items()}


def _row(r: dict[str, Any]) -> str:
    tl = "-" if r["train_loss"] is None else f"{r['train_loss']:.4f}"
    return (f"epoch {r['epoch']}: train loss {tl}, probe loss {r['probe_loss']:.4f}, "
            + ", ".join(f"{k} {r[k]:.4f}" for k in METRICS))


def result_table(result: dict[str, Any]) -> Table:
    """Every seed's and epoch's record of a ``probe_fusion`` result as a rich table."""
    cfg = result["config"]
    table = Table(title=f"probe {result['run']}: its fusion ({cfg['init']}) trained on frozen branches "
                        f"({cfg['train_split']}), scored on {cfg['split']} (readout "
                        f"{result['readout']['fusion_readout']}; union oracle {result['union_oracle']:.3f})")
    for col in ("seed", "epoch", "train loss", "probe loss", *METRICS):
        table.add_column(col, justify="right")
    for s in result["seeds"]:
        for r in s["epochs"]:
            table.add_row(str(s["seed"]), str(r["epoch"]),
                          "-" if r["train_loss"] is None else f"{r['train_loss']:.4f}",
                          f"{r['probe_loss']:.4f}", *(f"{r[k]:.4f}" for k in METRICS))
    return table
