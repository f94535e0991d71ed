"""Shared fixtures, each built once per test session: the mini world (built with the real SUMO, loaded by
the real devkit), its raster cache, one tiny trained run of the tiny preset in one process and the same
run over two gloo ranks, and one gloo job per world size for the rank-level checks of every test module.

Where SUMO is absent (an offline GPU node's image may have neither eclipse-sumo nor sumolib), the session's
world is a prebuilt one named by ``PARALLELNET_MINI_WORLD`` (a dataroot written by ``parallelnet world
--out DIR --preset mini --seed 0``; ``launch/gpu_bundle.sh`` carries one), copied so no test can change
it; without either, the tests that need the world are skipped, saying why. ``needs_sumo`` marks the
tests that run SUMO's binaries themselves (they are skipped without SUMO).

The trained runs are read-only: a test that writes into a run folder (``evaluate`` writes ``RUN/eval``)
works on a copy (``copy_run``). Every fixture that starts processes has its own wall-clock limit.

``make test`` runs the suite on two pytest-xdist workers (one a core; ``--dist loadfile``: a module's tests
stay on one worker, so its module fixtures are built once). The session fixtures are built once for both
workers: the first to need one builds it under a file lock in the session's shared temporary folder
(``shared``), the other waits and reads it. Without xdist the same code builds each once in the process.
"""

from __future__ import annotations

import importlib
import json
import os
import shutil
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from filelock import FileLock

from tests.settings import MINI_VERSION, ROOT, run_command, tiny_run_args

MINI_WORLD_ENV = "PARALLELNET_MINI_WORLD"


def _sumo_missing() -> str | None:
    """Why SUMO cannot run here (None when sumolib imports and netgenerate, netconvert and sumo are found)."""
    try:
        import sumolib  # noqa: F401
    except ImportError:
        return "SUMO is not installed (no sumolib; `pip install eclipse-sumo sumolib`)"
    from data.world.network import SumoError, sumo_binary

    try:
        for name in ("netgenerate", "netconvert", "sumo"):
            sumo_binary(name)
    except SumoError as e:
        return str(e)
    return None


SUMO_MISSING = _sumo_missing()
needs_sumo = pytest.mark.skipif(SUMO_MISSING is not None, reason=f"needs SUMO: {SUMO_MISSING}")


def pytest_configure(config: pytest.Config) -> None:
    torch.set_num_threads(1)


# --------------------------------------------------------------------- built once for every xdist worker
def shared(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], None]) -> Path:
    """The folder ``name`` of this session, ``build(folder)`` run into it once: under xdist, once for all
    workers (the controller's temporary folder, a file lock, a ``.done`` mark written after ``build``
    returned); a build that raised leaves no mark, so the next fixture that asks builds it again."""
    base = factory.getbasetemp()
    root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder, mark = root / f"shared-{name}", root / f"shared-{name}.done"
    with FileLock(str(root / f"shared-{name}.lock")):
        if not mark.exists():
            if folder.exists():
                shutil.rmtree(folder)
            folder.mkdir()
            build(folder)
            mark.touch()
    return folder


@pytest.fixture(scope="session")
def mini_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Dataroot of a ``mini`` world (version ``v1.0-mini``, seed 0), once per session: a copy of the
    prebuilt one that ``PARALLELNET_MINI_WORLD`` names, else freshly built with SUMO (skipped without it)."""
    return shared(tmp_path_factory, "mini-world", _mini_world) / "mini"


def _mini_world(folder: Path) -> None:
    root = folder / "mini"
    prebuilt = os.environ.get(MINI_WORLD_ENV, "")
    if prebuilt:
        src = Path(prebuilt)
        try:
            args = json.loads((src / "world.json").read_text())["arguments"]
        except (OSError, ValueError, KeyError) as e:
            pytest.fail(f"{MINI_WORLD_ENV}={prebuilt} is no world built by `parallelnet world` ({e}); build "
                        f"one with `parallelnet world --out DIR --preset mini --seed 0`", pytrace=False)
        if (args.get("preset"), args.get("seed")) != ("mini", 0) or not (src / MINI_VERSION).is_dir():
            pytest.fail(f"{MINI_WORLD_ENV}={prebuilt} holds preset {args.get('preset')!r} seed "
                        f"{args.get('seed')!r}; the tests need `--preset mini --seed 0` ({MINI_VERSION})",
                        pytrace=False)
        shutil.copytree(src, root)  # a copy: a test that changed it would change every later test's world
        return
    if SUMO_MISSING is not None:
        pytest.skip(f"no mini world: {SUMO_MISSING}; or set {MINI_WORLD_ENV}=DIR to a world built by "
                    "`parallelnet world --out DIR --preset mini --seed 0`")
    from data.world.build import build_world

    build_world(root, preset="mini", seed=0)


@pytest.fixture(scope="session")
def mini_version() -> str:
    """The mini world's version folder name."""
    return MINI_VERSION


@pytest.fixture(scope="session")
def quick_cache(mini_world: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A raster cache root (what ``data.cache`` names) holding the mini world's ``mini_val`` at the ``quick``
    preset's geometry (64 px), written by ``parallelnet rasterize --config quick --cache ROOT``."""
    from launch.cli import main

    def build(folder: Path) -> None:
        argv = ["--config", "quick", "--dataroot", str(mini_world), "--version", MINI_VERSION]
        cache = str(folder / "cache")
        assert main(["rasterize", *argv, "--split", "mini_val", "--cache", cache, "--quiet"]) == 0

    return shared(tmp_path_factory, "quick-cache", build) / "cache"


RUN_TIMEOUT_S = 300  # a tiny run's command, start to end (about 10 s on an idle 2-core machine)


def _train_command(cmd: list[str], what: str) -> None:
    proc = run_command(cmd, RUN_TIMEOUT_S)
    if proc.returncode != 0:
        pytest.fail(f"{what} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}", pytrace=False)


@pytest.fixture(scope="session")
def tiny_run(mini_world: Path, quick_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's tiny trained run (read-only): ``python launch/train.py`` (the script torchrun runs)
    with ``tests.settings.tiny_run_args``, in one process from the session cache: 2 epochs, 4 steps, a
    validation after each epoch, best.pt chosen on it."""
    def build(folder: Path) -> None:
        cmd = [sys.executable, str(ROOT / "launch" / "train.py"),
               *tiny_run_args(mini_world, quick_cache, folder / "run")]
        _train_command(cmd, "the session's tiny run")

    return shared(tmp_path_factory, "tiny-run", build) / "run"


@pytest.fixture(scope="session")
def tiny_run_2rank(mini_world: Path, quick_cache: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same run as ``tiny_run`` over two gloo ranks (read-only): ``parallelnet train ... --nproc 2``."""
    def build(folder: Path) -> None:
        cmd = [sys.executable, "-m", "launch.cli", "train",
               *tiny_run_args(mini_world, quick_cache, folder / "run"), "--nproc", "2"]
        _train_command(cmd, "the session's 2-rank tiny run")

    return shared(tmp_path_factory, "tiny-run-2rank", build) / "run"


@pytest.fixture
def copy_run(tmp_path: Path) -> Callable[[Path], Path]:
    """``copy_run(run)``: a copy of a run folder under this test's ``tmp_path`` (to write into)."""

    def copy(run: Path) -> Path:
        target = tmp_path / f"copy-of-{run.parent.name}"
        shutil.copytree(run, target)
        return target

    return copy


# ----------------------------------------------------------------------------------- shared gloo jobs
RANK_JOB_TIMEOUT_S = 200


@pytest.fixture(scope="session")
def rank_job(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
             ) -> Callable[[int, str], Path]:
    """``rank_job(world, "tests.test_x:task")`` -> the folder that task wrote: one gloo job of ``world``
    ranks runs every ``RANK_TASKS[world]`` of the collected test modules (``tests/rank_jobs.py``), once per
    session, under the job's own timeout; a job that failed fails each test that reads it, with its error."""
    from tests.rank_jobs import run_job

    modules = sorted({item.module.__name__ for item in request.session.items
                      if getattr(item, "module", None) is not None})
    done: dict[int, Path | BaseException] = {}

    def folder(world: int, task: str) -> Path:
        if world not in done:
            tasks = [f"{m}:{t}" for m in modules
                     for t in getattr(importlib.import_module(m), "RANK_TASKS", {}).get(world, ())]
            try:
                done[world] = shared(tmp_path_factory, f"rank-job-{world}",
                                     lambda out: run_job(out, world, tasks, RANK_JOB_TIMEOUT_S))
            except Exception as err:  # noqa: BLE001 - reported to every test of the job
                done[world] = err
        result = done[world]
        if isinstance(result, BaseException):
            pytest.fail(f"the shared {world}-rank job failed: {result}", pytrace=False)
        path = result / task.replace(":", ".")
        assert path.is_dir(), f"{task} is not a RANK_TASKS[{world}] task of a collected module"
        return path

    return folder


# ------------------------------------------------------------------------------ the order xdist hands out
# With ``--dist loadfile --no-loadscope-reorder`` (the Makefile) each worker takes the next file in this
# order when it is free: the longest files first (longest processing time first), so that no long file
# starts last and leaves the other worker idle; the rest keep their order.
LONGEST_FIRST = ("test_world_seeds.py", "test_preemption.py", "test_runner.py", "test_cli_errors.py",
                 "test_torchrun.py", "test_layouts.py", "test_gpu_path.py", "test_train.py",
                 "test_evaluate.py", "test_measured.py", "test_trace.py", "test_api.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order
