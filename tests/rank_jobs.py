"""One gloo job per world size for the tests' rank-level checks (``tests/conftest.py: rank_job``).

Starting a rank costs about 2 s of CPU (torch's import) on the 2-core machine, more than most rank-level
checks take, so the suite starts each world size once: a test module lists its checks as
``RANK_TASKS = {world: ("task", ...)}``, module-level functions ``task(folder: Path)`` that every rank of
the job calls in turn with the default process group up (gloo, one thread a rank, process-group timeout
``PG_TIMEOUT_S``, so a rank waiting on a dead peer fails instead of waiting); each writes what its test
reads under its own ``folder``. A task may build any mesh of the job's world size. Between tasks the ranks
meet at a barrier; a task that raises ends the job (its peers may be waiting on it), naming the task.
World size 1 runs in the test process itself (no rank to start).
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import torch
import torch.distributed as dist

from parallel_backbones.distributed import free_port, init_distributed, launch, shutdown_distributed

PG_TIMEOUT_S = 30.0


def _run_tasks(out_dir: str, tasks: list[str]) -> None:
    init_distributed(timeout_s=PG_TIMEOUT_S, device="cpu")
    try:
        for spec in tasks:
            module, name = spec.split(":")
            folder = Path(out_dir) / spec.replace(":", ".")
            folder.mkdir(parents=True, exist_ok=True)
            torch.set_num_threads(1)  # equal thread counts: the references run on one thread
            torch.manual_seed(0)
            try:
                getattr(importlib.import_module(module), name)(folder)
            except Exception as err:
                raise RuntimeError(f"{spec}: {type(err).__name__}: {err}") from err
            dist.barrier()
    finally:
        shutdown_distributed()


def run_job(out_dir: Path, world: int, tasks: list[str], timeout_s: float) -> None:
    """Run ``tasks`` (``"module:function"``) on ``world`` ranks, writing under ``out_dir``."""
    if world > 1:
        launch(_run_tasks, world, (str(out_dir), tasks), join_timeout_s=timeout_s)
        return
    saved = {k: os.environ.get(k) for k in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE",
                                            "MASTER_ADDR", "MASTER_PORT")}
    threads = torch.get_num_threads()
    os.environ.update({"RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0", "LOCAL_WORLD_SIZE": "1",
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(free_port())})
    try:
        _run_tasks(str(out_dir), tasks)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        torch.set_num_threads(threads)
