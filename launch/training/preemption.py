"""Stop signals in a training process: SIGTERM and SIGUSR1 (what a scheduler sends before it kills a job)
ask the run to stop at the next step boundary with its state saved, instead of ending the process.

    with stop_signals():          # installed once per process (nested uses share it)
        ...
        signum = agreed_signal()  # collective under torch.distributed: every rank takes the same decision

The handler only records the signal, so a second one (during the checkpoint) changes nothing. SIGXFSZ is
ignored while installed: a write past the file size limit (``ulimit -f``) then fails with ``EFBIG``, which
the run reports, instead of killing the process. What happens at a stop is ``launch.training.fit``'s
(docs/training.md, "Preemption").
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any

from parallel_backbones.distributed import agreed_max
from parallel_backbones.ranks import STOP_SIGNALS

_state: dict[str, Any] = {"depth": 0, "received": 0, "old": {}}


def _record(signum: int, frame: Any) -> None:
    if not _state["received"]:
        _state["received"] = signum


@contextlib.contextmanager
def stop_signals() -> Iterator[None]:
    """Record SIGTERM / SIGUSR1 (and ignore SIGXFSZ) in this block; the handlers before it come back at
    the end of the outermost block. Outside the main thread nothing is installed (Python's rule)."""
    main = threading.current_thread() is threading.main_thread()
    if main and _state["depth"] == 0:
        _state["received"] = 0
        _state["old"] = {s: signal.signal(s, _record) for s in STOP_SIGNALS}
        _state["old"][signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    _state["depth"] += 1
    try:
        yield
    finally:
        _state["depth"] -= 1
        if main and _state["depth"] == 0:
            for s, handler in _state["old"].items():
                signal.signal(s, handler)
            _state["old"] = {}


def received() -> int:
    """The first stop signal this process received in the block (0: none)."""
    return int(_state["received"])


def agreed_signal() -> int:
    """The stop signal of any rank of the job (the largest number; 0: none), the same on every rank
    (collective: one all-reduce of one integer under torch.distributed; this process's alone otherwise)."""
    return agreed_max(received())


def signal_name(signum: int) -> str:
    """``SIGTERM`` for 15."""
    return signal.Signals(signum).name
