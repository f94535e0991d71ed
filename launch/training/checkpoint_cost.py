"""What a step checkpoint costs: ``python -m launch.training.checkpoint_cost --config paper [--steps 3]``.

Builds the config's model and Adam state (one optimizer step on random inputs, so the moments exist),
writes ``last.pt`` the way training does (``make_checkpoint`` + ``save_keeping_previous``: serialized in
memory, written, fsynced, renamed) three times into a temporary folder beside ``--dir``, and prints its
size, the time of one write, this machine's write speed, the measured step time (``--steps`` > 0: CPU
training steps at the config's batch) and the share of step time that ``train.checkpoint_every`` N costs
for a few N, at the measured step and at a given one (``--step-s``, e.g. a GPU's). docs/training.md
quotes its output.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import torch

from launch import runs
from launch.config import RunConfig, load_config
from launch.training.fit import make_optimizer
from parallel_backbones.checkpoint import make_checkpoint, save_keeping_previous
from parallel_backbones.engine import LocalEngine, ModelLoss
from parallel_backbones.model import build_model


def _step(engine: LocalEngine, optimizer: torch.optim.Optimizer, cfg: RunConfig, n_layers: int) -> float:
    b, s = cfg.train.batch_size, cfg.raster.image_size
    images = torch.randint(0, 256, (b, n_layers, 3, s, s), dtype=torch.uint8)
    t0 = time.perf_counter()
    optimizer.zero_grad(set_to_none=True)
    engine.train_step(images, torch.randn(b, 3), torch.randn(b, 12, 2))
    optimizer.step()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m launch.training.checkpoint_cost")
    parser.add_argument("--config", default="paper")
    parser.add_argument("--steps", type=int, default=0, help="CPU training steps to time (0: none)")
    parser.add_argument("--step-s", type=float, default=0.1, help="a step time to price it at (s)")
    parser.add_argument("--dir", type=Path, default=Path("."), help="where to write (its disk is timed)")
    args = parser.parse_args(argv)
    # without timed steps, one step of 2 samples makes the Adam moments (their size is the batch's alone)
    cfg = load_config(args.config, ["train.device=cpu", *([] if args.steps else ["train.batch_size=2"])])
    torch.manual_seed(0)
    model = build_model(cfg.model)
    engine = LocalEngine(model, ModelLoss.of(model, cfg.loss), torch.device("cpu"))
    optimizer = make_optimizer(engine.named_parameters(), cfg.optim)
    n = len(cfg.model.branch_layers)
    steps = [_step(engine, optimizer, cfg, n) for _ in range(max(1, args.steps))]
    step_s = min(steps[1:] or steps) if args.steps else None
    arch = dataclasses.asdict(cfg.model)
    times = []
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        for _ in range(3):
            t0 = time.perf_counter()
            state = engine.checkpoint_state(optimizer)
            ckpt = make_checkpoint(None, arch, step=1, model_state=state[0], optimizer_state=state[1])
            path = save_keeping_previous(ckpt, *runs.resume_checkpoints(tmp))
            times.append(time.perf_counter() - t0)
        size = path.stat().st_size
    write_s = min(times)
    print(f"{args.config}: last.pt {size / 2**20:.0f} MB, one write {write_s:.2f} s "
          f"({size / 2**20 / write_s:.0f} MB/s here, {len(times)} writes, best)")
    for label, s in (("measured CPU step", step_s), ("given step", args.step_s)):
        if s is None:
            continue
        shares = ", ".join(f"every {k}: {100 * write_s / (k * s):.2f} %" for k in (10, 100, 500, 1000))
        print(f"{label} {s:.3f} s -> {shares}")


if __name__ == "__main__":
    main()
