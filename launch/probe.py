"""Retrain a ParallelNet run's fusion alone on its frozen branches: is the fusion the limit, or its inputs?

    parallelnet probe --run runs/study/parallelnet-s0                        # fine-tune the run's fusion
    parallelnet probe --run RUN --init fresh --seed 0 --seed 1 --set model.fusion_readout=minade
    parallelnet probe --run RUN --epochs 0 --split train_val                 # the run's own numbers only

The run's branches (``best.pt``, eval mode: BatchNorm with its running statistics) run once over the
training split (``--train-split``, default the run's ``data.train_split``) and the probe split
(``--split``, default the run's selection split ``data.val_split``); their hypotheses (trajectories
[S, N, K_b, 12, 2], logits [S, N, K_b]) and pooled features [S, N, D] stay in memory. Then the run's fusion
module, with its trained weights (``--init checkpoint``) or the same architecture re-initialised
(``--init fresh``; then ``--set model.fusion_dim=...`` and the other ``FRESH_FUSION_KEYS`` give it
another architecture), is trained on them alone: ``--epochs`` passes over the training split in a data
order seeded by ``--seed``, Adam at ``--lr``, batches of ``--batch-size``, the run's fused loss
(``fusion.losses.total_loss`` with the run's ``[loss]``, or with ``--set loss.KEY=VALUE``, and no
hypotheses: the auxiliary term has nothing to train, the branches never change). After epoch 0 (no
training: the run as trained, the same numbers ``parallelnet evaluate`` computes in the agent frame) and
after every epoch, the probe split is scored: the fused loss (``probe_loss``), minADE_5/10 and
MissRate_5/10 of the fused output under the run's readout (``--set model.fusion_readout=R`` as for
``evaluate``), and the union oracle (best of the N x K_b hypotheses, fixed by the branches).

What it tells: if a fusion trained longer, or afresh, on the same frozen inputs scores no better than the
jointly trained one, while its training loss keeps falling and its ``probe_loss`` rises, the fusion is not
under-trained: what its inputs say about the scene limits the ranking, not the fusion's training
(``docs/model.md``, point 17). Nothing is written to the run folder; ``--out FILE.json`` gets every
epoch's record (written to a temporary name and renamed). One process, CPU or ``--device cuda``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.console import Console
from rich.table import Table
from torch import Tensor, nn

from data.atomic import atomic_path
from data.metrics import prediction_metrics
from fusion.losses import total_loss
from parallel_backbones.branch import BranchOutput

console = Console()
err_console = Console(stderr=True, soft_wrap=True)
INITS = ("checkpoint", "fresh")
FRESH_FUSION_KEYS = tuple(f"model.fusion_{k}" for k in ("decoder", "dim", "heads", "layers", "inducing",
                                                       "use_feature", "layer_norm"))
METRICS = ("minADE_5", "minADE_10", "MissRate_5", "MissRate_10")


class ProbeError(RuntimeError):
    """The probe cannot run (not a ParallelNet run, bad option); the message names the fix."""


@dataclass
class ProbeConfig:
    """What ``probe`` trains and scores (see the module docstring)."""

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
    from launch.evaluate import INFERENCE_OVERRIDES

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
    """
    from launch.config import load_config
    from launch.trainer import build_dataset, load_run_model
    from parallel_backbones.checkpoint import INFERENCE_FIELDS
    from parallel_backbones.model import build_fusion

    cfg.validate()
    overrides = list(overrides or [])
    run_overrides, fusion_overrides = split_probe_overrides(overrides, cfg.init)
    model, run_cfg = load_run_model(run_dir, overrides=run_overrides)
    if not hasattr(model, "forward_with_hypotheses"):
        raise ProbeError(f"{run_dir} is a {run_cfg.model.arch} run: the probe retrains ParallelNet's fusion, "
                         "and only ParallelNet has branches and a fusion")
    fusion_cfg = run_cfg.model  # the architecture of the fusion the probe trains
    if fusion_overrides:
        fusion_cfg = load_config(str(Path(run_dir) / "config.toml"), overrides).model
    device = torch.device(cfg.device)
    model = model.to(device)
    run_train, run_val = run_cfg.data.splits()
    train_split, split = cfg.train_split or run_train, cfg.split or run_val
    data = {}
    for name, s, limit in (("train", train_split, cfg.max_train_samples), ("probe", split, 0)):
        if progress:
            console.print(f"[dim]branches over {s} ...[/dim]")
        data[name] = frozen_outputs(model, build_dataset(run_cfg, s), device, max_samples=limit)
    train, probe = data["train"], data["probe"]
    loss_cfg, score_cfg = run_cfg.loss, dataclasses.replace(run_cfg.loss, fallback="closest")
    runs = []
    for seed in cfg.seeds:
        torch.manual_seed(seed)  # fresh weights and the loss.fallback = "random" draws
        if cfg.init == "checkpoint":
            fusion = copy.deepcopy(model.fusion)
        else:
            fusion = build_fusion(fusion_cfg, model.branches[0].feature_dim).to(device)
        opt = torch.optim.Adam(fusion.parameters(), lr=cfg.lr)
        generator = torch.Generator().manual_seed(seed)
        records = [{"epoch": 0, "train_loss": None, **score_split(fusion, probe, score_cfg, device)}]
        if progress:
            console.print(f"seed {seed} " + _row(records[-1]))
        for epoch in range(1, cfg.epochs + 1):
            fusion.train()
            order = torch.randperm(len(train), generator=generator)
            sums = {"loss": 0.0, "fused_cls": 0.0, "fused_reg": 0.0}
            for i in range(0, len(order), cfg.batch_size):
                rows = order[i:i + cfg.batch_size]
                loss, terms = total_loss(fusion(train.hypotheses(rows, device)), None,
                                         train.target[rows].to(device), loss_cfg)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                for k in sums:
                    sums[k] += float(terms[k]) * len(rows)
            records.append({"epoch": epoch, "train_loss": sums["loss"] / len(order),
                            "train_cls": sums["fused_cls"] / len(order),
                            "train_reg": sums["fused_reg"] / len(order),
                            **score_split(fusion, probe, score_cfg, device)})
            if progress:
                console.print(f"seed {seed} " + _row(records[-1]))
        runs.append({"seed": seed, "epochs": records})
    return {
        "run": str(run_dir), "config": asdict(cfg) | {"train_split": train_split, "split": split},
        "overrides": overrides, "readout": {k: getattr(fusion_cfg, k) for k in INFERENCE_FIELDS},
        "fusion": {k: v for k, v in asdict(fusion_cfg).items() if k.startswith("fusion_")},
        "loss": asdict(run_cfg.loss), "train_samples": len(train), "split_samples": len(probe),
        "union_oracle": union_oracle(probe), "seeds": runs,
    }


def _row(r: dict[str, Any]) -> str:
    tl = "-" if r["train_loss"] is None else f"{r['train_loss']:.4f}"
    return (f"epoch {r['epoch']}: train loss {tl}, probe loss {r['probe_loss']:.4f}, "
            + ", ".join(f"{k} {r[k]:.4f}" for k in METRICS))


def print_table(result: dict[str, Any]) -> None:
    """Every seed's and epoch's record as a rich table."""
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
    console.print(table)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``parallelnet probe`` options."""
    parser.add_argument("--run", type=Path, required=True, help="a ParallelNet run folder (its best.pt)")
    parser.add_argument("--init", default="checkpoint", choices=INITS,
                        help="start from the run's trained fusion or re-initialise it")
    parser.add_argument("--epochs", type=int, default=10,
                        help="passes over the training split (0: score the run as trained)")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam's learning rate (constant)")
    parser.add_argument("--batch-size", type=int, default=32, help="training samples a step")
    parser.add_argument("--seed", type=int, action="append", default=None,
                        help="data order (and fresh weights) seed; repeat for several (none given: 0)")
    parser.add_argument("--train-split", default="", help="\"\": the run's training split")
    parser.add_argument("--split", default="",
                        help="scored split; \"\": the run's selection split (data.val_split)")
    parser.add_argument("--max-train-samples", type=int, default=0, help="> 0: the first rows only")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="a readout setting (model.fusion_readout, model.fusion_radius), a loss.KEY "
                        "the probe trains with, or with --init fresh a model.fusion_* architecture "
                        "setting (repeat)")
    parser.add_argument("--out", type=Path, default=None, help="write the records to this JSON file")


def run(args: argparse.Namespace) -> int:
    """Entry of ``parallelnet probe``."""
    if args.threads < 0:
        err_console.print(f"error: --threads {args.threads} must be >= 0 (0: torch's default)")
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = ProbeConfig(args.init, args.epochs, args.lr, args.batch_size, args.seed or [0], args.train_split,
                      args.split, args.max_train_samples, args.device)
    try:
        result = probe_fusion(args.run, cfg, args.overrides)
    except (ProbeError, ValueError, FileNotFoundError, RuntimeError) as e:
        err_console.print(f"error: {e}")
        return 2
    print_table(result)
    if args.out is not None:
        with atomic_path(args.out) as tmp:
            tmp.write_text(json.dumps(result, indent=1) + "\n")
        console.print(f"wrote {args.out}")
    return 0
