"""The benchmarks' interleaved rounds (launch/benchmarks/rounds.py): the order that makes a drifting
machine cost every layout alike, the capacity paired round by round, and a real in-process run of a
layout, the capacity's lone process and the costs on the tiny model."""

from __future__ import annotations

import statistics

import pytest

from launch.benchmarks.capacity import capacity_record
from launch.benchmarks.harness import BenchSpec, Layout, make_config
from launch.benchmarks.rounds import Rounds, interleave, run_rounds


class _DriftingMachine:
    """A virtual clock whose every step takes ``1 + t / 100`` units: a machine slowing down linearly."""

    def __init__(self) -> None:
        self.t = 0.0

    def turn(self, times: list[list[float]], steps: int = 3):  # noqa: ANN201 - a test helper
        def run() -> None:
            cost = []
            for _ in range(steps):
                d = 1 + self.t / 100
                self.t += d
                cost.append(d)
            times.append(cost)
        return run


def _round_medians(times: list[list[float]]) -> float:
    return statistics.median(statistics.median(t) for t in times)


@pytest.mark.parametrize("repeats", [2, 4, 6])
def test_interleaved_rounds_cost_identical_work_alike_on_a_drifting_machine(repeats: int) -> None:
    machine = _DriftingMachine()
    a: list[list[float]] = []
    b: list[list[float]] = []
    interleave([machine.turn(a), machine.turn(b)], repeats)
    assert len(a) == len(b) == repeats
    assert _round_medians(a) == pytest.approx(_round_medians(b), rel=0.01)
    # the same work timed one after the other: the later one looks slower by the drift
    seq = _DriftingMachine()
    a2: list[list[float]] = []
    b2: list[list[float]] = []
    interleave([seq.turn(a2)], repeats)
    interleave([seq.turn(b2)], repeats)
    assert _round_medians(b2) > 1.05 * _round_medians(a2)


def test_interleave_syncs_before_every_turn_and_reports_every_round() -> None:
    calls: list[str] = []
    interleave([lambda: calls.append("A"), lambda: calls.append("B")], 2,
               sync=lambda: calls.append("|"), done=lambda r: calls.append(f"r{r}"))
    assert "".join(calls) == "|A|Br0|B|Ar1"


def test_the_capacity_pairs_each_round_alone_with_the_same_round_at_once() -> None:
    # round 0 fast, round 1 twice as slow, in both the lone process and the two at once: 2.0 each round
    rec = capacity_record([0.1, 0.2], [[0.1, 0.2], [0.1, 0.2]])
    assert rec["capacity"] == pytest.approx(2.0) and rec["rounds"] == pytest.approx([2.0, 2.0])
    rec = capacity_record([0.1, 0.1], [[0.1, 0.12], [0.1, 0.12]])  # the pair shares a core in round 1
    assert rec["rounds"] == pytest.approx([2.0, 2 * 0.1 / 0.12])
    assert rec["per_process_ms"] == pytest.approx([110.0, 110.0])
    with pytest.raises(ValueError, match="rounds"):
        capacity_record([0.1, 0.1], [[0.1], [0.1, 0.1]])


def test_a_real_round_run_in_this_process_times_the_layout_the_capacity_and_the_costs() -> None:
    cfg = make_config("quick", [], quick=True, device="cpu")
    spec = BenchSpec(cfg, Layout("single", 1, 1), batch=4, warmup=1, steps=2, repeats=2)
    res = run_rounds(Rounds([spec], capacity=(1,), costs=True))
    assert len(res.times) == 1 and [len(r) for r in res.times[0]] == [2, 2]
    assert all(t > 0 for r in res.times[0] for t in r)
    assert res.capacity[1]["capacity"] == pytest.approx(1.0) and len(res.capacity[1]["rounds"]) == 2
    assert res.costs is not None and res.costs["rounds"]["timed"] == 2  # one pass a round (ceil(2 / 2))
    assert len(res.costs["branches"]) == len(cfg.model.branch_layers) and res.costs["optimizer_s"] > 0
    with pytest.raises(ValueError, match="same warmup"):
        run_rounds(Rounds([spec, BenchSpec(cfg, Layout("single", 1, 1), 4, 1, 3, 2)]))
