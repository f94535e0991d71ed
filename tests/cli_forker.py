"""Many ``parallelnet`` command lines, each in a process of its own, without paying the interpreter and
torch start-up for each: ``python -m tests.cli_forker JOBS.json`` imports ``launch.cli`` and ``PRELOAD``
once, then forks one child a command (``PARALLEL`` at a time). A child is the command as ``python -m
launch.cli ARGV`` runs it: it changes into ``cwd``, its stdout and stderr are files, it runs
``launch.cli.main(argv)`` and exits through the interpreter's normal exit (``atexit`` handlers run) with
``main``'s status, 1 and the traceback for an exception that escapes, as the real entry point would.

    JOBS.json: [{"argv": [...], "cwd": DIR, "stdout": FILE, "stderr": FILE, "rc": FILE}, ...]

Each child writes its exit status to ``rc`` (read by the parent from ``waitpid``, so a child killed by a
signal reads as ``-signal`` as ``subprocess`` gives it). Used by tests/test_cli_errors.py.
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import traceback
from pathlib import Path

from launch import cli

PARALLEL = 2
# imported before the first fork: torch and the train command's modules (the imports every case makes;
# torch's own start-up thread is the one a DataLoader's forked workers inherit too)
PRELOAD = ("launch.config", "launch.commands.train")


def _child(job: dict) -> None:
    """In the forked child: run one command and exit with its status (never returns)."""
    os.chdir(job["cwd"])
    for fd, name in ((1, "stdout"), (2, "stderr")):
        f = os.open(job[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(f, fd)
        os.close(f)
    sys.argv = ["parallelnet", *job["argv"]]
    try:
        code = cli.main(job["argv"])
    except SystemExit as e:  # argparse and the commands' own exits
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if e.code is not None and not isinstance(e.code, int):
            print(e.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - what the interpreter would print for an uncaught exception
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    raise SystemExit(code)


def _status(wait_status: int) -> int:
    return -os.WTERMSIG(wait_status) if os.WIFSIGNALED(wait_status) else os.WEXITSTATUS(wait_status)


def main(path: str) -> int:
    jobs = json.loads(Path(path).read_text())
    for module in PRELOAD:
        importlib.import_module(module)
    running: dict[int, dict] = {}

    def reap() -> None:
        pid, status = os.wait()
        Path(running.pop(pid)["rc"]).write_text(str(_status(status)))

    for job in jobs:
        while len(running) >= PARALLEL:
            reap()
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _child(job)
        running[pid] = job
    while running:
        reap()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
