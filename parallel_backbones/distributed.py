"""Starting ranks: torchrun or our own spawner, the same code path after the environment is set.

* Under ``torchrun`` the environment (``RANK, LOCAL_RANK, WORLD_SIZE, LOCAL_WORLD_SIZE, MASTER_ADDR,
  MASTER_PORT``) is already there; :func:`init_distributed` reads it.
* :func:`launch` is the CPU fallback (detectron2-style ``launch()``): it starts ``nproc`` local
  processes (forked from a clean forkserver that imported torch once, or spawned), gives each the
  launcher's environment and working folder plus what torchrun would set (a free localhost port, or a
  ``FileStore`` file with ``init="file"``), and calls ``fn(*args)`` in each. If any rank raises or
  dies, the others are killed and :class:`DistributedRunError` carries the first error; SIGTERM / SIGUSR1
  are forwarded to the ranks, and ranks die with their launcher (``parallel_backbones.ranks``).

Ranks that wait on a dead peer leave by the process-group timeout (``timeout_s``), never hang.

Under ``torchrun --max-restarts`` on one node, every attempt keys its process groups in the agent's store
under its own prefix (``TORCHELASTIC_RESTART_COUNT``): the agent's TCP store outlives an attempt, and
without the prefix a restarted rank could read a dead rank's gloo/NCCL address and fail with "Connection
refused" (see docs/distributed.md, "Elastic restarts").
"""

from __future__ import annotations

import datetime
import logging
import os
import socket
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

# PREEMPTED_EXIT, DistributedRunError and JobPreempted: what launch's callers import from here
from parallel_backbones.ranks import (  # noqa: F401
    PREEMPTED_EXIT,
    DistributedRunError,
    JobPreempted,
    Supervisor,
    die_with,
    record_failure,
)

FILE_INIT_ENV = "PARALLELNET_INIT_FILE"
SPAWNED_ENV = "PARALLELNET_SPAWNED"  # set in the ranks :func:`launch` starts (they all see the same GPUs)
THREADS_ENV = "PARALLELNET_CORES"
START_METHODS = ("forkserver", "spawn")
# imported once by the forkserver, so that a rank starts in ~0.1 s instead of re-importing them (~5 CPU-s)
FORKSERVER_PRELOAD = ("torch", "torchvision", "parallel_backbones", "fusion", "data")

log = logging.getLogger("parallelnet.dist")


@dataclass(frozen=True)
class DistEnv:
    """What :func:`init_distributed` found: ranks, the device this rank uses and the backend."""

    rank: int
    world_size: int
    local_rank: int
    local_world_size: int
    device: torch.device
    backend: str


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago, outside the kernel's ephemeral range where one is
    known: between this probe and the bind of whoever uses it, the kernel never hands an ephemeral port
    out to another socket (gloo opens many), so only a process binding that very port could take it."""
    import random

    try:
        low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
        outside = [*range(10000, low), *range(high + 1, 65536)]
    except (OSError, ValueError):
        outside = []
    for port in random.Random().sample(outside, k=min(64, len(outside))):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # no range known: any free port
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def env_world_size() -> int:
    """``WORLD_SIZE`` from the environment (1 when unset)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def available_cores() -> int:
    """Cores this process may use (affinity mask, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def threads_per_rank(local_world_size: int, cores: int | None = None) -> int:
    """Intra-op threads for one rank so that the ranks of a node together use ``cores`` cores.

    ``cores`` defaults to ``$PARALLELNET_CORES`` or the affinity mask. torchrun's
    ``OMP_NUM_THREADS=1`` is overridden on purpose: the budget is shared explicitly here.
    """
    if cores is None:
        cores = int(os.environ.get(THREADS_ENV, "0")) or available_cores()
    return max(1, cores // max(1, local_world_size))


def rank_device(device: str | None, backend: str = "auto") -> str:
    """The device a rank of ``backend`` asks for when the run says ``device`` (``train.device``):
    ``auto`` (or ``None``) is CUDA when available, except that ``backend="gloo"`` with ``auto`` means the
    CPU (gloo on CUDA devices, several ranks sharing a GPU, is asked for by naming ``cuda``)."""
    if device in (None, "auto"):
        return "cpu" if backend == "gloo" or not torch.cuda.is_available() else "cuda"
    return device


def choose_backend(device: str | None = None, backend: str = "auto") -> tuple[str, torch.device, int]:
    """``(backend, device, local_rank)`` for this rank (``device`` as :func:`rank_device` resolves it).

    - CPU: gloo (``backend="nccl"`` is refused).
    - CUDA: the device is ``cuda:N`` when ``device`` names N, else ``LOCAL_RANK % device_count``: the GPU
      of its local rank under torchrun (every GPU visible), and the only visible one where a launcher
      shows each process one GPU (SLURM ``--gpus-per-task=1``, a Kubernetes pod). ``backend="auto"`` is
      NCCL, which needs a GPU a rank: more local ranks than visible GPUs are refused, naming the fix,
      where the ranks of a node see the same GPUs (torchrun, :func:`launch`, or more than one GPU
      visible). ``backend="gloo"`` with CUDA lets ranks share GPUs (the runner stages messages through
      the CPU).
    """
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(rank_device(device, backend))
    if backend not in ("auto", "gloo", "nccl"):
        raise RuntimeError(f"dist.backend={backend!r}; choose auto, gloo or nccl")
    if dev.type != "cuda":
        if backend == "nccl":
            raise RuntimeError("dist.backend=nccl needs CUDA devices; use dist.backend=gloo on the CPU")
        return "gloo", torch.device("cpu"), local_rank
    if not torch.cuda.is_available():
        raise RuntimeError(f"device {str(dev)!r} requested but no CUDA device is visible; use "
                           "train.device=cpu")
    count = torch.cuda.device_count()
    index = dev.index if dev.index is not None else local_rank % count
    if index >= count:
        raise RuntimeError(f"device cuda:{index} requested but only {count} CUDA device(s) are visible")
    chosen = "nccl" if backend == "auto" else backend
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", "1"))
    same_gpus = count > 1 or "TORCHELASTIC_RUN_ID" in os.environ or os.environ.get(SPAWNED_ENV) == "1"
    shared = dev.index is not None or (same_gpus and local_world > count)
    if chosen == "nccl" and local_world > 1 and shared:
        raise RuntimeError(
            f"NCCL needs one GPU a rank: {local_world} ranks on this node share "
            f"{'cuda:' + str(dev.index) if dev.index is not None else f'{count} GPUs'}; start at most "
            f"{count} processes a node, or set dist.backend=gloo with train.device=cuda (ranks share GPUs, "
            "messages staged through CPU memory)"
        )
    torch.cuda.set_device(index)
    return chosen, torch.device("cuda", index), local_rank


def init_distributed(
    timeout_s: float = 120.0, device: str | None = None, cores: int | None = None, backend: str = "auto"
) -> DistEnv:
    """Initialise the default process group from the environment (torchrun or :func:`launch`).

    Picks the backend and device with :func:`choose_backend` (and sets the CUDA device), or
    ``torch.set_num_threads`` per rank on the CPU.
    """
    import torch.distributed as dist

    rank = int(os.environ.get("RANK", "0"))
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    backend, dev, local_rank = choose_backend(device, backend)
    if dev.type == "cpu":
        torch.set_num_threads(threads_per_rank(local_world, cores))
    timeout = datetime.timedelta(seconds=float(timeout_s))
    if not dist.is_initialized():
        file_init = os.environ.get(FILE_INIT_ENV)
        kwargs: dict[str, Any] = {"backend": backend, "rank": rank, "world_size": world, "timeout": timeout}
        if file_init:
            kwargs["init_method"] = f"file://{file_init}"
        else:
            if "MASTER_ADDR" not in os.environ or "MASTER_PORT" not in os.environ:
                if world == 1:
                    os.environ.setdefault("MASTER_ADDR", "127.0.0.1")
                    os.environ.setdefault("MASTER_PORT", str(free_port()))
                else:
                    raise RuntimeError(
                        "WORLD_SIZE > 1 but MASTER_ADDR/MASTER_PORT are not set: start with torchrun or "
                        "`parallelnet train --nproc N`"
                    )
            prefix = elastic_store_prefix()
            if prefix is None:
                kwargs["init_method"] = "env://"
            else:  # the store of torchrun's agent, with this attempt's own key space
                store, _, _ = next(dist.rendezvous("env://", rank=rank, world_size=world, timeout=timeout))
                kwargs["store"] = dist.PrefixStore(prefix, store)
        if backend == "nccl":
            kwargs["device_id"] = dev
        dist.init_process_group(**kwargs)
    return DistEnv(rank, world, local_rank, local_world, dev, backend)


def elastic_store_prefix() -> str | None:
    """The key prefix of this torchrun attempt's process groups, or ``None`` to use the store as it is.

    torchrun's agent hosts the TCP store the workers rendezvous in (``TORCHELASTIC_USE_AGENT_STORE``) and
    keeps it across ``--max-restarts`` attempts, with the keys each attempt's process groups wrote (every
    rank's gloo or NCCL address). A restarted rank that looks up a peer before that peer has written its
    new key reads the dead attempt's address and fails ("Connection refused"), a race that the restart can
    lose or win. A prefix per attempt removes the stale keys from view. One node only: there the one agent
    numbers every rank's attempt alike; agents of several nodes count their restarts separately (see
    docs/distributed.md for multi-node restarts).
    """
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":
        return None
    if "TORCHELASTIC_RESTART_COUNT" not in os.environ:
        return None
    if os.environ.get("LOCAL_WORLD_SIZE") != os.environ.get("WORLD_SIZE"):
        if int(os.environ.get("TORCHELASTIC_MAX_RESTARTS", "0")) > 0 and os.environ.get("RANK") == "0":
            log.warning(
                "torchrun --max-restarts across several nodes with the agent's shared store: a restart can "
                "read a dead rank's address and fail ('Connection refused'); start torchrun with "
                "TORCH_DISABLE_SHARE_RDZV_TCP_STORE=1 (docs/distributed.md, Elastic restarts)"
            )
        return None
    return f"parallelnet/attempt_{int(os.environ['TORCHELASTIC_RESTART_COUNT'])}"


def agreed_value(key: str, proposal: str, timeout_s: float = 60.0) -> str:
    """One value that every rank of a torchrun job, and every restart of it, agrees on.

    Under torchrun's agent store (which outlives an attempt) the first rank to ask sets ``proposal`` under
    ``key`` and the other ranks and later attempts read it. Elsewhere under torchrun the job's
    ``TORCHELASTIC_RUN_ID`` (what every rank of the job shares), unless it is unset or ``none``; then, and
    in one process or in ranks that were handed their values (:func:`launch`), ``proposal``."""
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True" and "MASTER_ADDR" in os.environ:
        import torch.distributed as dist

        store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), is_master=False,
                              timeout=datetime.timedelta(seconds=timeout_s))
        return store.compare_set(f"parallelnet/{key}", "", proposal).decode()
    run_id = os.environ.get("TORCHELASTIC_RUN_ID", "")
    return run_id if run_id not in ("", "none") else proposal


def shutdown_distributed() -> None:
    """Destroy the default process group if one exists (call in ``finally``)."""
    import torch.distributed as dist

    if dist.is_initialized():
        dist.destroy_process_group()


def setup_rank_logging(label: str, level: int = logging.INFO) -> logging.Logger:
    """Route ``parallelnet.*`` logs to stderr with this rank's role as prefix."""
    root = logging.getLogger("parallelnet")
    root.setLevel(level)
    for h in list(root.handlers):
        if getattr(h, "_parallelnet_rank", False):
            root.removeHandler(h)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"%(asctime)s {label} %(levelname)s %(message)s", "%H:%M:%S"))
    handler._parallelnet_rank = True  # type: ignore[attr-defined]
    root.addHandler(handler)
    root.propagate = False
    return root


def _spawned(
    local_rank: int,
    fn: Callable[..., Any],
    nproc: int,
    init: str,
    address: str,
    cores: int | None,
    args: tuple[Any, ...],
    error_dir: str | None = None,
    parent_env: dict[str, str] | None = None,
    launcher_pid: int | None = None,
) -> None:
    if launcher_pid is not None:
        die_with(launcher_pid)
    if parent_env is not None:  # a forkserver's child has the server's environment, not the launcher's
        os.environ.clear()
        os.environ.update(parent_env)
    _rank_environment(local_rank, nproc, init, address, cores)
    try:
        fn(*args)
    except BaseException as err:
        status = getattr(err, "exit_status", None)
        if isinstance(status, int) and not isinstance(status, bool):  # a rank that stopped on purpose
            raise SystemExit(status) from None
        if error_dir is None:
            raise
        record_failure(error_dir, local_rank, err)
        raise


def _rank_environment(local_rank: int, nproc: int, init: str, address: str, cores: int | None) -> None:
    """What torchrun would set in rank ``local_rank`` of ``nproc`` (and the store of ``init``)."""
    os.environ.update({"RANK": str(local_rank), "LOCAL_RANK": str(local_rank), "WORLD_SIZE": str(nproc),
                       "LOCAL_WORLD_SIZE": str(nproc), "GROUP_RANK": "0", SPAWNED_ENV: "1"})
    if init == "file":
        os.environ[FILE_INIT_ENV] = address
    else:
        os.environ["MASTER_ADDR"] = "127.0.0.1"
        os.environ["MASTER_PORT"] = address
        os.environ.pop(FILE_INIT_ENV, None)
    if cores is not None:
        os.environ[THREADS_ENV] = str(cores)
    os.environ.setdefault("OMP_NUM_THREADS", str(threads_per_rank(nproc, cores)))


def agreed_max(value: int) -> int:
    """The largest ``value`` of every rank of the default process group (collective; ``value`` itself
    outside one): a decision any rank can ask for (a stop signal one rank received) taken by all."""
    import torch.distributed as dist

    if not dist.is_initialized() or dist.get_world_size() == 1:
        return value
    device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else "cpu"
    box = torch.tensor([value], dtype=torch.int64, device=device)
    dist.all_reduce(box, op=dist.ReduceOp.MAX)
    return int(box.item())


def launch(
    fn: Callable[..., Any],
    nproc: int,
    args: tuple[Any, ...] = (),
    *,
    init: str = "tcp",
    cores: int | None = None,
    join_timeout_s: float | None = None,
    start_method: str = "forkserver",
) -> None:
    """Run ``fn(*args)`` in ``nproc`` local processes set up exactly as torchrun would.

    Args:
        fn: a module-level (picklable) function; it calls :func:`init_distributed` itself.
        nproc: number of processes (ranks 0..nproc-1 on this node).
        args: positional arguments for ``fn``.
        init: ``"tcp"`` (a free localhost port) or ``"file"`` (a ``FileStore`` in a temp dir).
        cores: core budget shared by the ranks (default: this process's affinity mask).
        join_timeout_s: outer guard: kill everything if the job runs longer than this.
        start_method: ``"forkserver"`` (ranks forked from one clean server process per launcher that
            imported ``FORKSERVER_PRELOAD`` once, imports that do not initialise CUDA) or ``"spawn"``
            (each rank a fresh interpreter). Either way a rank sees the launcher's ``os.environ``,
            ``sys.path`` and working folder as they are at this call.

    SIGTERM and SIGUSR1 to the launcher are forwarded to every rank; ranks end (SIGKILL) when the
    launcher is gone (:func:`die_with`). A rank whose exception has an ``int`` ``exit_status`` exits with it.

    Raises:
        JobPreempted: the ranks stopped at a forwarded stop signal or exited ``PREEMPTED_EXIT``.
        DistributedRunError: a rank raised or died; the one-line message names the rank and its error,
            ``cause`` is that exception (as the rank raised it) and ``details`` its traceback.
    """
    import torch.multiprocessing as mp

    if nproc < 1 or init not in ("tcp", "file") or start_method not in START_METHODS:
        raise ValueError(f"launch needs nproc >= 1 (got {nproc}), init 'tcp' or 'file' (got {init!r}) and "
                         f"start_method one of {START_METHODS} (got {start_method!r})")
    if start_method == "forkserver":
        import multiprocessing

        multiprocessing.set_forkserver_preload(list(FORKSERVER_PRELOAD))  # no effect once the server runs
    with tempfile.TemporaryDirectory(prefix="parallelnet-launch-") as tmp:
        error_dir = str(Path(tmp) / "errors")
        os.makedirs(error_dir)
        address = str(Path(tmp) / "store") if init == "file" else str(free_port())
        spawn_args = (fn, nproc, init, address, cores, tuple(args), error_dir, dict(os.environ), os.getpid())
        ctx = mp.start_processes(_spawned, args=spawn_args, nprocs=nproc, join=False,
                                 start_method=start_method)
        Supervisor(ctx.processes, error_dir, join_timeout_s).run()
