"""``launch/train.py`` under torchrun, with one rank killed (SIGKILL) part-way through the first attempt.

    torchrun ... tests/torchrun_fault.py --kill-rank 1 --kill-at-step 4 --marker M --record DIR -- ARGS

Run by ``tests/test_torchrun.py``, not by pytest (``ARGS``: those of ``launch/train.py``). On the first
attempt (``TORCHELASTIC_RESTART_COUNT`` 0) the rank ``--kill-rank`` writes ``--marker`` and kills itself as
it enters its ``--kill-at-step``-th training step, the way a node or a process dies: no exception, no
cleanup. Every rank of every attempt appends to ``--record``/``attempt<A>.rank<R>`` a line ``load`` when
its engine loads a checkpoint and ``step`` for each training step it runs (what the test reads to know
the restart resumed). Everything else is ``launch/train.py`` unchanged, so the restart that torchrun's
agent makes goes through the real entry point and resumes from ``last.pt``.
"""

from __future__ import annotations

import argparse
import os
import runpy
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _arm(kill_at_step: int, marker: Path) -> None:
    from parallel_backbones.runner import FanInEngine

    real = FanInEngine.train_step
    calls = 0

    def train_step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        nonlocal calls
        calls += 1
        if calls == kill_at_step:
            marker.write_text(f"rank {os.environ['RANK']} killed at its training step {calls}\n")
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, *args, **kwargs)

    FanInEngine.train_step = train_step  # type: ignore[method-assign]


def _record(folder: Path) -> None:
    from parallel_backbones.runner import FanInEngine

    attempt, rank = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0"), os.environ["RANK"]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"attempt{attempt}.rank{rank}"

    def wrapped(real, what: str):  # type: ignore[no-untyped-def]
        def call(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            with open(path, "a") as f:
                f.write(what + "\n")
            return real(self, *args, **kwargs)
        return call

    FanInEngine.load_checkpoint_state = wrapped(FanInEngine.load_checkpoint_state, "load")  # type: ignore
    FanInEngine.train_step = wrapped(FanInEngine.train_step, "step")  # type: ignore[method-assign]


def main() -> None:
    argv = sys.argv[1:]
    if "--" not in argv:
        raise SystemExit("usage: torchrun_fault.py --kill-rank R --kill-at-step S --marker M -- TRAIN_ARGS")
    cut = argv.index("--")
    parser = argparse.ArgumentParser()
    parser.add_argument("--kill-rank", type=int, required=True)
    parser.add_argument("--kill-at-step", type=int, required=True)
    parser.add_argument("--marker", type=Path, required=True)
    parser.add_argument("--record", type=Path, required=True)
    args = parser.parse_args(argv[:cut])
    _record(args.record)
    first_attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0") == "0"
    if first_attempt and int(os.environ["RANK"]) == args.kill_rank:
        _arm(args.kill_at_step, args.marker)
    sys.argv = [str(ROOT / "launch" / "train.py"), *argv[cut + 1 :]]
    runpy.run_path(sys.argv[0], run_name="__main__")


if __name__ == "__main__":
    main()
