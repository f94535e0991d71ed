"""Bad input to the commands a user runs: each case is a process of its own running ``python -m
launch.cli ...`` that must exit with code 2, print exactly one line on stderr (the problem and its fix)
and nothing on stdout, and leave no output behind: the ``--out`` it names is not created, and a run
folder it was pointed at is byte for byte as it was.

The only other stderr lines allowed are a spawned rank's start line (``HH:MM:SS rank r/n [...] INFO ...``,
``parallel_backbones.distributed.setup_rank_logging``) in the case whose error a rank raises; under
torchrun, torchrun's own failure report follows the error, which must appear once, not once per rank.

The cases run concurrently (two at a time, one torch thread each) in one module fixture, on copies of the
session's tiny run (tests/conftest.py) or on it unchanged; each test checks one case's result. The
``launch.cli`` cases are forked from one interpreter that imported the CLI once (tests/cli_forker.py:
the same ``main``, exit status and output files, without the start-up of torch in each); the torchrun
case is a subprocess.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import torch

from tests.settings import TINY_PRESET, TINY_RUN_SEED, TINY_RUN_STEPS, TINY_TRAINING, repo_pythonpath

REPO = Path(__file__).resolve().parent.parent
RANK_START_LINE = re.compile(r"^\d\d:\d\d:\d\d rank \d+/\d+ \[[^\]]*\] INFO ")
CASE_TIMEOUT_S = 300
FORKED_TIMEOUT_S = 600  # every forked case, two at a time


@dataclass
class Case:
    """One bad command line: ``expect`` must be in its one stderr line; ``out`` must not exist afterwards
    and each folder of ``unchanged`` must be as before."""

    argv: list[str]
    expect: str
    out: Path | None = None
    unchanged: list[Path] = field(default_factory=list)
    torchrun: bool = False


@dataclass
class Result:
    rc: int
    stdout: str
    stderr: str
    before: dict[str, dict[str, str]]
    after: dict[str, dict[str, str]]


def _snapshot(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder`` (temporary files included)."""
    if not folder.exists():
        return {}
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update({"PYTHONPATH": repo_pythonpath(), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                "PARALLELNET_CORES": "1", "COLUMNS": "80", "TERM": "dumb"})
    return env


def _run(case: Case, cwd: Path) -> Result:
    before = {str(f): _snapshot(f) for f in case.unchanged}
    if case.torchrun:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", *case.argv]
    else:
        cmd = [sys.executable, "-m", "launch.cli", *case.argv]
    proc = subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=CASE_TIMEOUT_S)
    after = {str(f): _snapshot(f) for f in case.unchanged}
    return Result(proc.returncode, proc.stdout, proc.stderr, before, after)


def _tiny(world: Path, *extra: str) -> list[str]:
    """``train`` flags: the mini world, the tiny preset with tests/settings.py's data, then ``extra``."""
    flags = ["--config", TINY_PRESET, "--dataroot", str(world), "--version", "v1.0-mini"]
    for item in (*TINY_TRAINING, *extra):
        flags += ["--set", item]
    return flags


def _cases(tmp: Path, world: Path, cache: Path, run: Path) -> dict[str, Case]:
    def copy(name: str, *drop: str) -> Path:
        folder = tmp / "runs" / name
        shutil.copytree(run, folder)
        for f in drop:
            (folder / f).unlink()
        return folder

    def new(name: str) -> Path:
        return tmp / "out" / name

    cache_flag = f"data.cache={json.dumps(str(cache))}"
    damaged = copy("damaged", "last.prev.pt")  # its only checkpoint damaged (no older one to fall back to)
    (damaged / "last.pt").write_bytes(b"not a checkpoint")
    damaged_one = copy("damaged-one", "last.prev.pt")
    (damaged_one / "last.pt").write_bytes(b"not a checkpoint")
    early = copy("early", "last.pt", "last.prev.pt", "best.pt")  # stopped before its first checkpoint
    cacheless = copy("cacheless")  # its config names a cache that is gone
    toml = (cacheless / "config.toml").read_text()
    gone = json.dumps(str(tmp / "gone"))
    (cacheless / "config.toml").write_text(toml.replace(json.dumps(str(cache)), gone))
    cases = {
        # config values, refused before any work
        "fusion_heads=0": Case(["train", "--set", "model.fusion_heads=0", "--out", str(new("a"))],
                               "model.fusion_heads=0 must be >= 1", new("a")),
        "fusion_heads<0": Case(["train", "--set", "model.fusion_heads=-2", "--out", str(new("b"))],
                               "model.fusion_heads=-2 must be >= 1", new("b")),
        "best_metric typo": Case(["train", "--set", "train.best_metric=minADE5", "--out", str(new("c"))],
                                 "train.best_metric='minADE5' is not a validation value", new("c")),
        "log_every=0": Case(["train", "--set", "train.log_every=0", "--out", str(new("d"))],
                            "train.log_every=0 must be >= 1", new("d")),
        "betas of one": Case(["train", "--set", "optim.betas=[0.9]", "--out", str(new("e"))],
                             "optim.betas=[0.9] must be two numbers", new("e")),
        "eval_batch_size<0": Case(["train", "--set", "train.eval_batch_size=-1", "--out", str(new("f"))],
                                  "train.eval_batch_size=-1 must be >= 1", new("f")),
        "nproc 0": Case(["train", *_tiny(world), "--nproc", "0", "--out", str(new("g"))], "--nproc 0",
                        new("g")),
        "nproc -3": Case(["train", *_tiny(world), "--nproc", "-3", "--out", str(new("h"))], "--nproc -3",
                         new("h")),
        "resume without --out": Case(["train", "--resume"], "--resume needs --out"),
        # the data: a missing cache, a cache made with other raster settings, a bad dataroot under --nproc 2
        "cache missing": Case(["train", *_tiny(world, f"data.cache={json.dumps(str(tmp / 'nocache'))}"),
                               "--out", str(new("i"))], "no raster cache at", new("i")),
        "cache of another config": Case(
            ["train", *_tiny(world, cache_flag, "raster.seconds_of_history=2.5"), "--out", str(new("j"))],
            "was made with other settings", new("j")),
        "bad dataroot, 2 ranks": Case(
            ["train", *_tiny(tmp / "nowhere"), "--nproc", "2", "--out", str(new("k"))],
            "does not exist; build an embedded world", new("k")),
        "cuda without a GPU, 2 ranks": Case(
            ["train", *_tiny(world, "train.device=cuda"), "--nproc", "2", "--out", str(new("l"))],
            "no CUDA device is available; use train.device=cpu", new("l")),
        "a rank's own error": Case(  # the split is read by the ranks: a rank raises, its line is printed
            ["train", *_tiny(world, "data.train_split=nope", "gpu.channels_last=off"), "--nproc", "2",
             "--out", str(new("m"))],
            "unknown split 'nope'", new("m")),
        "layout that does not fit": Case(
            ["train", *_tiny(world, "dist.placement=dp=2"), "--nproc", "3", "--out", str(new("n"))],
            "cannot place 4 branches on 3 ranks", new("n")),
        "layout that does not fit, torchrun": Case(
            ["--nproc-per-node", "2", str(REPO / "launch" / "train.py"), *_tiny(world, "dist.placement=dp=3"),
             "--out", str(new("o"))], "cannot place 4 branches on 2 ranks", new("o"), torchrun=True),
        # run folders: what --resume refuses leaves them as they were
        "damaged last.pt, 2 ranks": Case(["train", "--out", str(damaged), "--resume", "--nproc", "2"],
                                         "last.pt is not a readable checkpoint", None, [damaged]),
        "damaged last.pt, 1 process": Case(["train", "--out", str(damaged_one), "--resume"],
                                           "last.pt is not a readable checkpoint", None, [damaged_one]),
        "resume another batch size": Case(
            ["train", "--out", str(run), "--resume", "--set", "train.batch_size=4"],
            "train.batch_size 8 -> 4", None, [run]),
        "resume another seed": Case(["train", "--out", str(run), "--resume", "--seed", "5"],
                                    f"train.seed {TINY_RUN_SEED} -> 5", None, [run]),
        "resume other samples": Case(
            ["train", "--out", str(run), "--resume", "--set", "data.max_train_samples=8"],
            "data.max_train_samples 16 -> 8", None, [run]),
        "resume before the first checkpoint": Case(
            ["train", "--out", str(early), "--resume"], "stopped before its first checkpoint", None, [early]),
        # evaluate
        "evaluate --batch-size 0": Case(["evaluate", "--run", str(run), "--batch-size", "0"],
                                        "--batch-size must be >= 1", None, [run]),
        "evaluate --workers -1": Case(["evaluate", "--run", str(run), "--workers", "-1"],
                                      "--workers must be >= 0", None, [run]),
        "evaluate, cache missing": Case(["evaluate", "--run", str(cacheless), "--no-timing"],
                                        "no raster cache at", None, [cacheless]),
        "evaluate --set a weight setting": Case(
            ["evaluate", "--run", str(run), "--set", "model.hidden=3"], "only the readout settings", None,
            [run]),
    }
    if torch.cuda.is_available():
        del cases["cuda without a GPU, 2 ranks"]
    return cases


@pytest.fixture(scope="module")
def results(
    tmp_path_factory: pytest.TempPathFactory, mini_world: Path, quick_cache: Path, tiny_run: Path
) -> tuple[dict[str, Case], dict[str, Result]]:
    tmp = tmp_path_factory.mktemp("cli-errors")
    cases = _cases(tmp, mini_world, quick_cache, tiny_run)
    cwd = tmp / "cwd"  # a command that wrongly wrote runs/... would write here
    cwd.mkdir()
    before = {k: {str(f): _snapshot(f) for f in c.unchanged} for k, c in cases.items()}
    with ThreadPoolExecutor(max_workers=1) as pool:  # the torchrun cases beside the forked commands
        torchrun = {k: pool.submit(_run, c, cwd) for k, c in cases.items() if c.torchrun}
        out = _run_forked({k: c for k, c in cases.items() if not c.torchrun}, tmp / "logs", cwd, before)
        out.update({k: f.result() for k, f in torchrun.items()})
    assert not any(cwd.iterdir()), f"a command wrote into its working folder: {list(cwd.iterdir())}"
    return cases, out


def _run_forked(cases: dict[str, Case], logs: Path, cwd: Path, before: dict[str, dict]) -> dict[str, Result]:
    """Every case as ``python -m launch.cli ARGV`` would run it, forked from one interpreter that imported
    the CLI once (tests/cli_forker.py), two at a time; -> each case's result (``before``: its snapshots)."""
    logs.mkdir()
    files = ("stdout", "stderr", "rc")
    jobs = [{"argv": c.argv, "cwd": str(cwd), **{f: str(logs / f"{i}.{f}") for f in files}}
            for i, c in enumerate(cases.values())]
    (logs / "jobs.json").write_text(json.dumps(jobs))
    proc = subprocess.Popen([sys.executable, "-m", "tests.cli_forker", str(logs / "jobs.json")], cwd=cwd,
                            env=_env(), start_new_session=True)
    try:
        assert proc.wait(timeout=FORKED_TIMEOUT_S) == 0, "the forker failed"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # a hung command: none of its processes is left
    out = {}
    for (k, c), job in zip(cases.items(), jobs, strict=True):
        rc = Path(job["rc"])
        assert rc.exists(), f"{k}: the command did not finish"
        out[k] = Result(int(rc.read_text()), Path(job["stdout"]).read_text(), Path(job["stderr"]).read_text(),
                        before[k], {str(f): _snapshot(f) for f in c.unchanged})
    return out


CASE_IDS = [
    "fusion_heads=0", "fusion_heads<0", "best_metric typo", "log_every=0", "betas of one",
    "eval_batch_size<0", "nproc 0", "nproc -3", "resume without --out", "cache missing",
    "cache of another config",
    "bad dataroot, 2 ranks", "cuda without a GPU, 2 ranks", "a rank's own error", "layout that does not fit",
    "layout that does not fit, torchrun", "damaged last.pt, 2 ranks", "damaged last.pt, 1 process",
    "resume another batch size",
    "resume another seed", "resume other samples", "resume before the first checkpoint",
    "evaluate --batch-size 0", "evaluate --workers -1", "evaluate, cache missing",
    "evaluate --set a weight setting",
]


@pytest.mark.timeout(900)
@pytest.mark.parametrize("name", CASE_IDS)
def test_bad_input_is_one_line_exit_2_and_leaves_nothing(
    name: str, results: tuple[dict[str, Case], dict[str, Result]]
) -> None:
    cases, out = results
    if name not in cases:
        pytest.skip("a CUDA device is visible: the case does not apply")
    case, res = cases[name], out[name]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith("  - ")]
    if name.startswith("layout that does not fit") and not case.torchrun:  # its layouts, as a list
        assert "\n  - " in res.stderr, res.stderr
    if case.torchrun:
        # both ranks failed with exit code 2; the error is printed by the node's first rank only
        assert res.rc != 0, res.stderr
        assert sum(case.expect in ln for ln in lines) == 1, res.stderr
        assert re.search(r"exitcode\s*:\s*2", res.stderr), res.stderr
    else:
        assert res.rc == 2, f"exit code {res.rc}\nstderr:\n{res.stderr}"
        errors = [ln for ln in lines if not RANK_START_LINE.match(ln)]
        assert len(errors) == 1, f"expected one stderr line, got:\n{res.stderr}"
        assert case.expect in errors[0], errors[0]
        assert "Traceback" not in res.stderr
        assert res.stdout == "", res.stdout
        if not name.endswith("rank's own error"):  # only there do ranks start (and log)
            assert len(lines) == 1, res.stderr
    if case.out is not None:
        assert not case.out.exists(), f"{case.out} was left behind: {list(case.out.rglob('*'))}"
    for folder in case.unchanged:
        assert res.after[str(folder)] == res.before[str(folder)], f"{folder} changed"


def test_a_damaged_checkpoint_gives_the_same_line_in_one_process_and_under_nproc_2(
    results: tuple[dict[str, Case], dict[str, Result]]
) -> None:
    _, out = results
    one, two = (out[f"damaged last.pt, {k}"].stderr.strip() for k in ("1 process", "2 ranks"))
    assert one.replace("damaged-one", "damaged") == two, f"--nproc 1:\n{one}\n--nproc 2:\n{two}"


# ------------------------------------------------------------------------ run folders a failure left
def _train_records(folder: Path) -> list[tuple[str, int, float]]:
    from data.atomic import read_jsonl

    records = read_jsonl(folder / "metrics.jsonl")
    return [(r["kind"], r["step"], r.get("loss", r.get("val_loss"))) for r in records]


@pytest.mark.timeout(300)
def test_a_folder_a_run_left_before_its_first_checkpoint_is_reused_by_a_new_run(
    tiny_run: Path, tmp_path: Path
) -> None:
    """A failure or Ctrl-C in the first epoch leaves config.toml, metrics.jsonl (maybe best.pt) and no
    last.pt: --resume says to start again, and a new run into the same folder replaces what it left."""
    from launch.config import load_config
    from launch.runs import RunFolderError, check_trainable
    from launch.training.trainer import train

    folder = tmp_path / "run"
    shutil.copytree(tiny_run, folder)
    (folder / "last.pt").unlink()
    (folder / "last.prev.pt").unlink()
    (folder / "best.pt").write_bytes(b"stale")
    with open(folder / "metrics.jsonl", "a") as f:
        f.write('{"kind": "train", "step": 7, "lo')  # a line cut short by the kill
    (folder / ".last.pt.x1y2.tmp").write_bytes(b"half a checkpoint")  # the killed writer's temporary file
    with pytest.raises(RunFolderError, match="stopped before its first checkpoint"):
        check_trainable(folder, resume=True)
    result = train(load_config(str(folder / "config.toml")), folder)
    assert result is not None and result.step == TINY_RUN_STEPS
    assert _train_records(folder) == _train_records(tiny_run)  # the same run, from the start, once
    assert torch.load(folder / "best.pt", weights_only=True)["step"] == torch.load(
        tiny_run / "best.pt", weights_only=True)["step"]
    assert not list(folder.glob(".*.tmp"))
    with pytest.raises(RunFolderError, match="already holds a run; pass --resume"):
        check_trainable(folder, resume=False)  # now it holds a checkpointed run


@pytest.mark.timeout(300)
def test_resume_drops_a_line_cut_short_and_says_what_changed(tiny_run: Path, tmp_path: Path) -> None:
    import io

    from rich.console import Console

    from data.atomic import read_jsonl
    from launch.config import load_config
    from launch.training.trainer import train

    folder = tmp_path / "run"
    shutil.copytree(tiny_run, folder)
    before = read_jsonl(folder / "metrics.jsonl")
    with open(folder / "metrics.jsonl", "a") as f:
        f.write('{"kind": "train", "step": 9, "loss": 1')  # no newline: cut short, never a record
    assert read_jsonl(folder / "metrics.jsonl") == before
    text = io.StringIO()
    epochs = TINY_RUN_STEPS // 2  # 2 steps an epoch
    cfg = load_config(str(folder / "config.toml"), [f"train.epochs={epochs + 1}"])
    result = train(cfg, folder, resume=True, console=Console(file=text, width=200))
    assert result is not None and result.step == TINY_RUN_STEPS + 2
    n = TINY_RUN_STEPS
    steps = [(r["kind"], r["step"]) for r in before] + [("launch", n), ("train", n + 1), ("train", n + 2),
                                                        ("val", n + 2)]
    assert [(r["kind"], r["step"]) for r in read_jsonl(folder / "metrics.jsonl")] == steps
    assert f"with changed settings: train.epochs: {epochs} -> {epochs + 1}" in text.getvalue()
    (folder / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2, oops}\n{"step": 3}\n')
    with pytest.raises(ValueError, match=r"metrics.jsonl:2 is not a JSON record"):
        read_jsonl(folder / "metrics.jsonl")  # damage inside the log is not a cut write: named


def test_help_says_each_default_once() -> None:
    """``--help`` of every subcommand names an option's default once: not the help text's "default: X"
    followed by argparse's "(default: X)", and no "(default: None)"."""
    import argparse

    from launch import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    twice = []
    for name, p in sub.choices.items():
        for action in p._actions:
            text = (cli.HelpFormatter(name)._get_help_string(action) or "").replace(
                "%(default)s", str(action.default))
            if text.lower().count("default") > 1 or "(default: None)" in text:
                twice.append(f"{name} {'/'.join(action.option_strings)}: {text}")
    assert twice == []
    plain = argparse.ArgumentDefaultsHelpFormatter("x")._get_help_string
    evaluate = sub.choices["evaluate"]
    split = next(a for a in evaluate._actions if "--split" in a.option_strings)
    # what the check catches without the formatter
    assert plain(split).replace("%(default)s", str(split.default)).lower().count("default") == 2
