"""The per-rank timeline (launch/training/trace.py, launch/training/gantt.py): ``bench train --trace`` over
two real gloo ranks, the backward-span rule on the real tiny model, ``train.trace_steps`` in a real run;
and ``bench plan`` on that benchmark's train.json (its capacity, costs and measured rows)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from launch.training.gantt import breakdown, load_trace
from launch.training.trace import Tracer, parse_trace_steps
from tests.settings import ROOT, subprocess_env, tiny_run_args

BENCH_TIMEOUT_S = 240


def _spans(path: Path, step: int) -> dict[str, list[tuple[float, float]]]:
    out: dict[str, list[tuple[float, float]]] = {}
    for name, _, s, a, b in load_trace(path).spans:
        if s == step:
            out.setdefault(name, []).append((a, b))
    return out


@pytest.fixture(scope="module")
def bench_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench-trace")
    cmd = [sys.executable, str(ROOT / "launch" / "bench.py"), "train", "--quick", "--only", "single1,branch",
           "--micro-batches", "1", "--skip-executors", "--trace-steps", "2",
           "--out", str(out), "--trace", str(out / "trace")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=BENCH_TIMEOUT_S, env=subprocess_env())
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return out


def test_bench_trace_has_every_part_of_a_fan_in_step_on_every_rank(bench_trace: Path) -> None:
    folder = bench_trace / "trace" / "branch-x2-m1"
    docs = {r: json.loads((folder / f"trace-rank{r}.json").read_text()) for r in (0, 1)}
    for r, doc in docs.items():  # Chrome trace: complete events with numeric ts / dur, pid = rank
        xs = [e for e in doc["traceEvents"] if e["ph"] == "X"]
        assert xs and all(e["pid"] == r and e["dur"] >= 0 and isinstance(e["ts"], float) for e in xs)
    r0, r1 = _spans(folder / "trace-rank0.json", 2), _spans(folder / "trace-rank1.json", 2)
    for name in ("branch 0 forward", "branch 1 forward", "branch 0 backward", "branch 1 backward",
                 "fusion forward", "loss", "fusion + loss backward", "wait recv <- 1", "send -> 1",
                 "all_reduce", "optimizer step"):
        assert name in r0, name
    for name in ("branch 2 forward", "branch 3 backward", "send -> 0", "wait recv <- 0", "optimizer step"):
        assert name in r1, name
    assert "branch 0 forward" not in r1 and "fusion forward" not in r1  # rank 1 holds branches 2, 3 only
    (s0, s1), = r1["step 2"]
    assert all(s0 - 1e-4 <= a <= b <= s1 + 1e-4 for k, v in r1.items() for a, b in v if k != "data wait")
    # the order of the protocol: forwards, then the send, the gradient's receive, then the backwards
    assert max(b for _, b in r1["branch 3 forward"]) <= r1["send -> 0"][0][0]
    assert r1["wait recv <- 0"][0][1] <= min(a for a, _ in r1["branch 3 backward"])
    assert r0["wait recv <- 1"][0][1] <= r0["fusion forward"][0][0]
    # the fusion's gradients leave before rank 0 runs its own backbones' backward
    assert r0["send -> 1"][0][0] <= min(a for a, _ in r0["branch 0 backward"])
    png = folder / "step.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((bench_trace / "train.json").read_text())["trace"]["branch-x2-m1"]["ranks"]
    for rank in summary:
        assert 0 <= rank["busy_ms"] <= rank["step_ms"] and rank["idle_ms"] >= -1e-3
        assert rank["forward_ms"] > 0 and rank["backward_ms"] > 0 and rank["optimizer_ms"] > 0


def test_backward_spans_follow_the_backward_calls() -> None:
    """Two backward calls (one a micro-batch) give two spans a branch; one backward over two forwards
    (DDP's single backward) gives one; every span ends after it starts."""
    from launch.config import load_config
    from launch.training.build import model_for_data

    torch.manual_seed(0)
    cfg = load_config("tiny", [])
    model = model_for_data(cfg, None)
    images = torch.randint(0, 256, (2, 4, 3, 64, 64), dtype=torch.uint8)
    state = torch.randn(2, 3)
    tracer = Tracer(0, torch.device("cpu"))

    def loss_of(b: torch.nn.Module, i: int) -> torch.Tensor:
        return sum(f.float().sum() for f in b(images[:, i], state))

    with tracer.attached(model):
        with tracer.step(1):
            for _ in range(2):
                loss_of(model.branches[0], 0).backward()
        with tracer.step(2):
            torch.autograd.backward([loss_of(model.branches[1], 1), loss_of(model.branches[1], 1)])
    back = [(s.name, s.step) for s in tracer.spans if s.cat == "backward"]
    assert back == [("branch 0 backward", 1), ("branch 0 backward", 1), ("branch 1 backward", 2)]
    assert all(s.end > s.start for s in tracer.spans if s.cat in ("backward", "forward"))
    assert not any(s.step == 2 and s.name.startswith("branch 0") for s in tracer.spans)
    torch.autograd.backward(loss_of(model.branches[0], 0))  # hooks removed, no step: nothing recorded
    assert len([s for s in tracer.spans if s.cat == "backward"]) == 3


def test_trace_steps_parse_and_refuse() -> None:
    assert parse_trace_steps("3,4") == [3, 4]
    assert parse_trace_steps("2-4, 7") == [2, 3, 4, 7]
    assert parse_trace_steps("") == []
    from launch.config import load_config  # one step as a bare number on the command line: --set ...=3
    assert parse_trace_steps(load_config("quick", ["train.trace_steps=3"]).train.trace_steps) == [3]
    for bad in ("x", "0", "3-a"):
        with pytest.raises(ValueError, match="train.trace_steps"):
            parse_trace_steps(bad)


def test_a_training_run_traces_its_trace_steps(mini_world: Path, quick_cache: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "launch" / "train.py"),
           *tiny_run_args(mini_world, quick_cache, out, "train.trace_steps=2-3", "train.max_steps=3")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=BENCH_TIMEOUT_S, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr[-3000:]
    trace = load_trace(out / "trace" / "trace-rank0.json")
    assert {s for _, _, s, _, _ in trace.spans} == {2, 3}
    names = {n for n, *_ in trace.spans}
    assert {"branch 0 forward", "branch 3 backward", "fusion forward", "loss", "optimizer step",
            "data wait"} <= names
    bd = breakdown(trace, 3)
    assert bd["data_ms"] > 0 and bd["forward_ms"] > 0 and bd["busy_ms"] <= bd["step_ms"]
    assert (out / "trace" / "step.png").stat().st_size > 10_000


def test_plan_command_predicts_every_w_and_validates_the_measured_rows(bench_trace: Path,
                                                                       tmp_path: Path) -> None:
    from launch.cli import main

    bench = bench_trace
    train = json.loads((bench / "train.json").read_text())
    assert set(train["capacity"]) == {"1", "2"} and train["capacity"]["1"]["capacity"] == pytest.approx(1.0)
    assert len(train["capacity"]["2"]["rounds"]) == train["repeats"]  # timed in the layouts' rounds
    assert train["costs"]["rounds"]["timed"] >= train["repeats"]
    assert len(train["costs"]["branches"]) == 4 and train["costs"]["param_bytes"] > 0
    assert set(train["costs"]["branches"][0]["fwd_bwd_s"]) == {"B", "B/2", "B/4"}  # batch 4: 4, 2, 1
    ar = train["capacity"]["2"]["allreduce"]  # the CPU link: gloo all-reduces of the gradient bytes
    assert ar["bytes"][0] == train["costs"]["param_bytes"]
    assert len(ar["idle"]) == len(ar["after_compute"]) == 2
    out = tmp_path / "plan"
    assert main(["bench", "plan", "--gpus", "8", "--from", str(bench / "train.json"), "--out", str(out),
                 "--set", "link.intra=pcie"]) == 0
    plan = json.loads((out / "plan.json").read_text())
    worlds = {r["world_size"] for r in plan["rows"]}
    assert set(range(1, 7)) <= worlds and 7 not in worlds  # batch 4: 7 replicas of anything need 7 samples
    assert {b["world_size"] for b in plan["best"]} == worlds and all(b["why"] for b in plan["best"])
    assert all(r["predicted_samples_per_s"] > 0 for r in plan["rows"])
    assert {v["label"] for v in plan["validation"]} == {"single process, 1 thread", "branch-parallel x2, m=1"}
    assert all(v["measured_samples_per_s"] > 0 for v in plan["validation"])
    assert (out / "plan.png").read_bytes()[:4] == b"\x89PNG"
    assert main(["bench", "plan", "--gpus", "2", "--from", str(bench / "train.json"), "--out", str(out)]) == 0
    link = json.loads((out / "plan.json").read_text())["link"]
    assert link["intra"] == "measured" and link["sync_gbps"] is not None  # no link.intra: the measured one
    assert main(["bench", "plan", "--from", str(tmp_path / "missing.json"), "--out", str(out)]) == 1
