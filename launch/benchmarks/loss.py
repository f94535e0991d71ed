"""Loss benchmark: the vectorised MTP loss (fusion.losses.mtp_loss) vs the devkit's MTPLoss.

    parallelnet bench loss                      # batch 100, 12 modes, 1 thread (the issue's setting)
    python -m launch.benchmarks.loss --batch 100 --modes 12 --threads 1

Times forward + backward of both on the same random batch (modes near the ground truth so the devkit
takes its deterministic path), reports the median and spread over repeats, the speed-up, and checks that
both give the same value: when they do not, the speed-up would compare two different computations, so the
benchmark fails (``BenchmarkError``) and writes nothing. Writes ``<out>/loss.json``.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_json

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent.parent))

GOAL_SPEEDUP = 50.0
SAME_VALUE_ATOL = 1e-5


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=int, default=100, help="batch size")
    parser.add_argument("--modes", type=int, default=12, help="modes K")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats (median reported)")


def _batch(b: int, k: int):
    import torch

    g = torch.Generator().manual_seed(0)
    target = (torch.randn(b, 12, 2, generator=g) * 0.3 + torch.tensor([0.0, 1.0])).cumsum(1)
    modes = target[:, None] + 0.5 * torch.randn(b, k, 12, 2, generator=g)
    logits = torch.randn(b, k, generator=g)
    return modes, logits, target


def _time(fn, n: int, repeats: int) -> list[float]:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t0) / n)
    return out


def _measure(batch: int, k: int, repeats: int, quick: bool) -> tuple[list[float], list[float], float, float]:
    """Forward + backward of ours and of the devkit's ``MTPLoss`` on the same batch: (our times, the
    devkit's times, our value, the devkit's value); ``BenchmarkError`` when the values differ."""
    import torch
    from nuscenes.prediction.models.mtp import MTPLoss

    from fusion.losses import mtp_loss
    from launch.benchmarks import BenchmarkError

    modes, logits, target = _batch(batch, k)
    m_ours, l_ours = modes.clone().requires_grad_(), logits.clone().requires_grad_()
    m_dev, l_dev = modes.clone().requires_grad_(), logits.clone().requires_grad_()
    devkit = MTPLoss(k)

    def ours() -> float:
        m_ours.grad = l_ours.grad = None
        loss, _ = mtp_loss(m_ours, l_ours, target)
        loss.backward()
        return float(loss)

    def dev() -> float:
        m_dev.grad = l_dev.grad = None
        loss = devkit(torch.cat([m_dev.reshape(batch, -1), l_dev], 1), target.unsqueeze(1))
        loss.backward()
        return float(loss)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the devkit converts grad tensors to floats
        v_ours, v_dev = ours(), dev()
        if not abs(v_ours - v_dev) < SAME_VALUE_ATOL:
            raise BenchmarkError(
                f"the losses differ on the benchmark batch (ours {v_ours:.6f}, the devkit's MTPLoss "
                f"{v_dev:.6f}, more than {SAME_VALUE_ATOL:g} apart): a speed-up would compare two different "
                "computations; nothing was written (fix fusion.losses.mtp_loss first)"
            )
        t_dev = _time(dev, 1 if quick else 3, repeats)
    t_ours = _time(ours, 5 if quick else 50, repeats)
    return t_ours, t_dev, v_ours, v_dev


def _print(result: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"MTP loss forward+backward, batch {result['batch']}, {result['modes']} modes, "
                        f"{result['threads']} thread(s)")
    for col in ("implementation", "median ms", "min-max ms", "speed-up"):
        table.add_column(col)
    table.add_row("devkit MTPLoss", f"{result['devkit_ms']:.2f}",
                  f"{result['devkit_ms_min']:.2f}-{result['devkit_ms_max']:.2f}", "1x")
    table.add_row("fusion.losses.mtp_loss", f"{result['ours_ms']:.3f}",
                  f"{result['ours_ms_min']:.3f}-{result['ours_ms_max']:.3f}", f"{result['speedup']:.0f}x")
    console = Console(stderr=True)
    console.print(table)
    verdict = "[green]meets[/]" if result["speedup"] >= GOAL_SPEEDUP else "[red]misses[/]"
    same = result["same_value"]
    console.print(f"{verdict} the goal of {GOAL_SPEEDUP:.0f}x; same value as the devkit: {same}")


def run_loss_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Run the benchmark; returns (and writes) the result dict (times in milliseconds).

    :raises BenchmarkError: the two losses differ on the batch (nothing is written)."""
    import torch

    quick = bool(getattr(args, "quick", False))
    batch, k = args.batch, args.modes
    repeats = 2 if quick else args.repeats
    torch.set_num_threads(args.threads)
    t_ours, t_dev, v_ours, v_dev = _measure(batch, k, repeats, quick)
    med_o, med_d = statistics.median(t_ours) * 1e3, statistics.median(t_dev) * 1e3
    result = {
        "benchmark": "loss",
        "batch": batch,
        "modes": k,
        "threads": args.threads,
        "repeats": repeats,
        "ours_ms": med_o,
        "ours_ms_min": min(t_ours) * 1e3,
        "ours_ms_max": max(t_ours) * 1e3,
        "devkit_ms": med_d,
        "devkit_ms_min": min(t_dev) * 1e3,
        "devkit_ms_max": max(t_dev) * 1e3,
        "speedup": med_d / med_o,
        "goal_speedup": GOAL_SPEEDUP,
        "same_value": True,
        "ours_value": v_ours,
        "devkit_value": v_dev,
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "loadavg": os.getloadavg(),
            "torch": torch.__version__,
        },
        "date": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    _print(result)
    out = Path(getattr(args, "out", None) or "report/bench")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "loss.json", result, indent=2)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="two short repeats")
    parser.add_argument("--out", default="report/bench", help="folder for loss.json")
    add_arguments(parser)
    run_loss_benchmark(parser.parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
