"""Run-config overrides and helpers shared by the tests that train the ``tiny`` preset
(launch/presets/tiny.toml, the one tiny setting of tests and benchmarks) from the session's raster cache."""

from __future__ import annotations

import json
import os
import signal
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CACHE_SPLIT = "mini_val"  # the split of the session's quick_cache (tests/conftest.py)
TINY_PRESET = "tiny"
MINI_VERSION = "v1.0-mini"
PG_TIMEOUT_S = 30  # every distributed run of the tests: a rank waiting on a dead peer fails within this

# the tiny preset (16 training and 8 validation samples, batches of 8: 2 steps an epoch) trained and
# validated on the session cache's split
TINY_TRAINING = [f"data.train_split={CACHE_SPLIT}", f"data.val_split={CACHE_SPLIT}"]

# The session's tiny run (tests/conftest.py: tiny_run, tiny_run_2rank) and every run that must equal it
# (torchrun, --nproc 2): 2 epochs (4 steps) with the flags below. Named here rather than inherited, because
# other presets' defaults move: the readout (`top`, what the readout tests compare against), validation
# that chooses best.pt even on the reported mini split, the random best-mode fallback (whose training
# draws must not leak into validation), the memory format by its rule (`auto`: `on`, not a timing).
TINY_RUN = [
    *TINY_TRAINING,
    "loss.fallback=random",
    "model.fusion_readout=top",
    "train.selection=best",
    "gpu.channels_last=auto",
    f"dist.timeout_s={PG_TIMEOUT_S}",
]
TINY_RUN_EPOCHS = 2
TINY_RUN_SEED = 1  # not the default 0: the runs show that --seed reaches the run
TINY_RUN_STEPS = 4


def tiny_run_args(world: Path, cache: Path, out: Path | None, *sets: str) -> list[str]:
    """The arguments of ``parallelnet train`` / ``launch/train.py`` (no subcommand) that train the session's
    tiny run from ``cache`` into ``out`` (no ``--out``: the default run folder), ``sets`` added last."""
    flags = ["--config", TINY_PRESET, "--dataroot", str(world), "--version", MINI_VERSION,
             "--epochs", str(TINY_RUN_EPOCHS), "--seed", str(TINY_RUN_SEED)]
    for kv in (*TINY_RUN, f"data.cache={json.dumps(str(cache))}", *sets):
        flags += ["--set", kv]
    return flags + (["--out", str(out)] if out is not None else [])


def repo_pythonpath() -> str:
    """``PYTHONPATH`` for a test's subprocess: this checkout first, then what the test process was given
    (an offline GPU node's bundled wheels live in a ``--target`` folder named there)."""
    return os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))


def subprocess_env(**extra: str) -> dict[str, str]:
    """The environment of a test's subprocess: this checkout importable, one thread a process."""
    return {**os.environ, "PYTHONPATH": repo_pythonpath(), "OMP_NUM_THREADS": "1", **extra}


def run_command(cmd: list[str], timeout_s: float, cwd: Path | None = None,
                env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``cmd`` in its own process group, its output captured; past ``timeout_s`` the whole group (ranks a
    launcher started too) is killed and ``TimeoutError`` raised: a hang is a failure, never a wait."""
    proc = subprocess.Popen(cmd, cwd=cwd, env=env or subprocess_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        what = " ".join(cmd[:4])
        raise TimeoutError(f"{what} ... ran past {timeout_s:.0f} s; killed\n{err[-3000:]}") from None
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)
