"""Watching a launcher's local ranks: how a rank's failure is recorded and reported, stop signals
forwarded, ranks that outlive their launcher, and a rank the kernel killed for memory.

* :func:`record_failure` (in the rank) and :func:`first_failure` (in the launcher): the earliest error of a
  job, the cause, reported as one line (:class:`DistributedRunError`).
* :class:`Supervisor` (in the launcher): waits for the ranks; forwards SIGTERM and SIGUSR1 to them and
  waits up to ``STOP_GRACE_S`` for them to stop (:class:`JobPreempted`); kills the others when one fails;
  reports a rank ended by SIGKILL with the memory the ranks held when last seen.
* :func:`die_with` (in the rank): SIGKILL itself as soon as its launcher is gone.

``PREEMPTED_EXIT`` (75, ``EX_TEMPFAIL``: "try again") is the exit status of a rank, and of ``parallelnet
train``, that stopped at a stop signal with its state saved: resumable (docs/training.md).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from data.atomic import atomic_open, atomic_write_json

PREEMPTED_EXIT = 75
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)
STOP_GRACE_S = 30.0  # what torchrun's agent and SLURM's default KillWait give workers after SIGTERM


class DistributedRunError(RuntimeError):
    """A rank of a spawned job failed. The message is one line (the rank and its error's last line);
    ``cause`` is the rank's exception itself where it could be carried back (``None`` when the rank died
    without one), ``details`` its traceback."""

    def __init__(self, message: str, cause: BaseException | None = None, details: str = "") -> None:
        super().__init__(message)
        self.cause = cause
        self.details = details


def one_line(err: BaseException) -> str:
    """``Type: message`` of an exception on one line."""
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def record_failure(error_dir: str, local_rank: int, err: BaseException) -> None:
    """Record when this rank failed: peers of a failed rank fail too (connection closed, timeouts), and the
    launcher reports the earliest failure, the cause, not whichever exit it saw first."""
    import pickle
    import time
    import traceback

    try:  # the exception itself, so that the launcher can report it as one process would
        with atomic_open(Path(error_dir) / f"rank{local_rank}.pickle", "wb") as f:
            pickle.dump(err, f)
    except Exception:  # noqa: BLE001 - an exception that does not pickle: the text below suffices
        pass
    record = {"time": time.time(), "rank": local_rank, "traceback": traceback.format_exc(),
              "error": one_line(err)}
    atomic_write_json(Path(error_dir) / f"rank{local_rank}.json", record)


def die_with(pid: int) -> None:
    """End this process (SIGKILL) as soon as the process ``pid`` (its launcher) is gone, so that no rank
    goes on writing after its launcher died: a daemon thread waits on the launcher's pidfd (polls its
    ``/proc`` entry where there is none). torch's own parent-death signal (SIGINT when the forkserver
    exits) is cleared: the forkserver is not the launcher, and SIGINT would end a rank as a success."""
    import ctypes
    import select
    import threading
    import time

    try:
        ctypes.CDLL(None).prctl(1, 0, 0, 0, 0)  # PR_SET_PDEATHSIG, 0: none
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    try:
        fd: int | None = os.pidfd_open(pid)
    except (AttributeError, OSError):
        fd = None
        if not Path("/proc").is_dir():  # pragma: no cover - no way to watch it
            return

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while alive(pid):
                time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="launcher-watchdog", daemon=True).start()


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


@dataclass(frozen=True)
class Failure:
    rank: int
    error: str  # one line
    traceback: str
    exception: BaseException | None


def first_failure(error_dir: str) -> Failure | None:
    """The earliest failure recorded by :func:`_spawned`, if any."""
    import json
    import pickle

    records = []
    for f in Path(error_dir).glob("rank*.json"):
        try:
            records.append(json.loads(f.read_text()))
        except (OSError, ValueError):
            continue
    if not records:
        return None
    first = min(records, key=lambda r: r["time"])
    rank = int(first["rank"])
    try:
        with open(Path(error_dir) / f"rank{rank}.pickle", "rb") as fh:
            exception = pickle.load(fh)  # written by this job's own ranks, in this job's temporary folder
    except Exception:  # noqa: BLE001 - not written or not readable: the text still says what happened
        exception = None
    return Failure(rank, str(first.get("error", "")), str(first["traceback"]), exception)



class JobPreempted(DistributedRunError):
    """The ranks stopped at a stop signal (SIGTERM or SIGUSR1): the run resumes from its last checkpoint."""


def _meminfo_kb(key: str) -> int:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    return 0


def _rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class Supervisor:
    """Wait for the ranks ``processes`` (``multiprocessing`` processes) of one launch to exit.

    :meth:`run` returns when every rank exited 0; raises :class:`JobPreempted` when they stopped at a stop
    signal (forwarded from this process, or received by a rank: exit ``PREEMPTED_EXIT``) and
    :class:`DistributedRunError` when one failed (the others are killed), when ranks still run
    ``STOP_GRACE_S`` after a stop signal, or past ``timeout_s`` (both killed)."""

    def __init__(self, processes: Sequence[Any], error_dir: str, timeout_s: float | None) -> None:
        self.procs, self.error_dir, self.timeout_s = list(processes), error_dir, timeout_s
        self.deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self.signals: list[int] = []
        self.stop_deadline: float | None = None
        self.memory: tuple[float, str] | None = None  # (when, what the ranks held)

    def run(self) -> None:
        """Supervise until every rank exited (see the class)."""
        import threading
        from multiprocessing.connection import wait

        main = threading.current_thread() is threading.main_thread()
        old = {s: signal.signal(s, self._forward) for s in STOP_SIGNALS} if main else {}
        try:
            while True:
                codes = [p.exitcode for p in self.procs]
                self._check(codes)
                if all(c is not None for c in codes):
                    return self._finish(codes)
                self._check_time()
                self._sample_memory()
                wait([p.sentinel for p, c in zip(self.procs, codes, strict=True) if c is None], timeout=1.0)
        except BaseException:
            self._kill()
            raise
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)

    def _forward(self, signum: int, frame: Any) -> None:
        if not self.signals:
            self.stop_deadline = time.monotonic() + STOP_GRACE_S
        self.signals.append(signum)
        for p in self.procs:
            try:
                os.kill(p.pid, signum)
            except (ProcessLookupError, TypeError):  # exited, or not started
                pass

    def _kill(self) -> None:
        for p in self.procs:
            if p.exitcode is None:
                p.kill()
        for p in self.procs:
            p.join(timeout=10)

    def _check(self, codes: list[int | None]) -> None:
        stopped = {0, PREEMPTED_EXIT, *(-s for s in self.signals)}
        bad = [(i, c) for i, c in enumerate(codes) if c is not None and c not in stopped]
        if bad:
            raise self._failure(*bad[0])

    def _finish(self, codes: list[int | None]) -> None:
        if PREEMPTED_EXIT in codes or self.signals:
            name = signal.Signals(self.signals[0]).name if self.signals else "a stop signal"
            raise JobPreempted(f"the {len(self.procs)} ranks stopped at {name}: preempted, resumable")

    def _check_time(self) -> None:
        now, n = time.monotonic(), len(self.procs)
        if self.stop_deadline is not None and now > self.stop_deadline:
            raise JobPreempted(f"{n} ranks still ran {STOP_GRACE_S:.0f} s after "
                               f"{signal.Signals(self.signals[0]).name}; killed (the run resumes from its "
                               "checkpoint before)")
        if self.deadline is not None and now > self.deadline:
            raise DistributedRunError(f"the {n}-rank job exceeded {self.timeout_s:.0f} s; terminated")

    def _sample_memory(self) -> None:
        try:
            rss = sum(_rss_kb(p.pid) for p in self.procs if p.exitcode is None)
            avail, total = _meminfo_kb("MemAvailable"), _meminfo_kb("MemTotal")
        except (OSError, ValueError):  # pragma: no cover - no /proc
            return
        self.memory = (time.monotonic(), f"the ranks held {rss / 2**20:.1f} GB with {avail / 2**20:.1f} GB "
                                         f"of {total / 2**20:.1f} GB still available")

    def _failure(self, rank: int, code: int) -> DistributedRunError:
        n, first = len(self.procs), first_failure(self.error_dir)
        if first is not None and code == 1:
            return DistributedRunError(f"rank {first.rank} of {n} failed first: {first.error}",
                                       first.exception, first.traceback)
        if first is not None and first.rank != rank:
            return DistributedRunError(
                f"rank {rank} of {n} exited with code {code}; the first error was on rank {first.rank}: "
                f"{first.error}", first.exception, first.traceback)
        if code == 1:
            return DistributedRunError(f"rank {rank} of {n} failed (exit code 1) without a traceback")
        what = f"rank {rank} of {n} exited with code {code}"
        if code < 0:
            what += f" (signal {signal.Signals(-code).name})"
        if code == -signal.SIGKILL:
            seen = "" if self.memory is None else (
                f"; {time.monotonic() - self.memory[0]:.0f} s before, {self.memory[1]}")
            what += (": probably out of memory (the kernel's OOM killer sends SIGKILL" + seen + "); start "
                     "fewer ranks (--nproc) or lower train.batch_size")
        return DistributedRunError(what)
