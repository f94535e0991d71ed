"""``pb.distribute``, the public fan-in API, on a model that is not ParallelNet (``examples/fanin_toy.py``:
two camera CNNs of different widths and a vector MLP; tensor, tuple and dict inputs; dict, NamedTuple and
tensor outputs; the wide camera costs most of the total).

Over 1, 2 and 3 real gloo ranks (the shared jobs of ``tests/rank_jobs.py``), without a process group, and
under ``torchrun --nproc_per_node 2``, a few plain SGD steps (no Adam or clipping to hide a wrong gradient
scale) equal one plain PyTorch process: the losses, and each branch's and the fusion's parameter changes
relative to their size. ``auto`` gives the dominant branch a rank of its own; every bad input is refused
with one line before any rank trains.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from torch import Tensor, nn

import parallel_backbones as pb
from examples.fanin_toy import FanInToy, loss_fn, synthetic_batch, train
from parallel_backbones.batch import call_branch
from parallel_backbones.cost_placement import assign_rows
from tests.settings import ROOT, run_command, subprocess_env

STEPS = 3
LR = 0.05

# (name, world size, placement, extra distribute arguments)
LAYOUTS = [
    ("W=1 auto", 1, "auto", {}),
    ("W=2 auto", 2, "auto", {}),
    ("W=2 by hand m=2", 2, [[0, 2], [1]], {"micro_batches": 2}),
    ("W=3 auto", 3, "auto", {}),
    ("W=3 dedicated fusion", 3, [[1, 2], [0]], {"dedicated_fusion": True}),
]


def reference(steps: int = STEPS) -> tuple[dict[str, Tensor], dict[str, Tensor], list[float]]:
    """One plain PyTorch process: (initial parameters, final parameters, losses)."""
    torch.manual_seed(0)
    model = FanInToy()
    init = {k: v.detach().clone() for k, v in model.named_parameters()}
    opt = torch.optim.SGD(model.parameters(), lr=LR)
    losses = []
    for step in range(steps):
        batch = synthetic_batch(step)
        outputs = [call_branch(b, x) for b, x in zip(model.branches, model.branch_inputs(batch), strict=True)]
        loss = loss_fn(model.fuse(outputs, batch), batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
        losses.append(loss.item())
    return init, {k: v.detach().clone() for k, v in model.named_parameters()}, losses


def assert_same_training(state: dict[str, Tensor], losses: list[float]) -> None:
    """Each branch's and the fusion's parameter change equals one process's, relative to its size."""
    init, ref, ref_losses = reference(len(losses))
    assert losses == pytest.approx(ref_losses, rel=1e-5)
    groups = {f"branches.{i}." for i in range(3)} | {"fusion."}
    for group in groups:
        keys = [k for k in ref if k.startswith(group)]
        want = torch.cat([(ref[k] - init[k]).flatten() for k in keys])
        got = torch.cat([(state[k] - init[k]).flatten() for k in keys])
        assert want.norm() > 1e-3 * torch.cat([init[k].flatten() for k in keys]).norm(), group  # it trained
        assert float((got - want).norm() / want.norm()) < 1e-4, f"{group} moved differently"


def toy_task(folder: Path) -> None:
    """Every layout of ``LAYOUTS`` with this job's world size: STEPS SGD steps, rank 0's whole state."""
    world = dist.get_world_size()
    for name, w, placement, extra in LAYOUTS:
        if w != world:
            continue
        torch.manual_seed(0)
        engine = pb.distribute(FanInToy(), loss_fn, placement=placement, verbose=False, **extra)
        opt = torch.optim.SGD(engine.parameters(), lr=LR)
        losses = []
        for step in range(STEPS):
            losses.append(engine.train_step(engine.column(synthetic_batch(step))))
            opt.step()
            opt.zero_grad()
        pred = engine.predict(synthetic_batch(0))
        state = engine.full_state_dict()
        if dist.get_rank() == 0:
            torch.save({"losses": losses, "layout": engine.layout, "state": state, "pred": pred},
                       folder / f"{name}.pt")


def column_sizes_task(folder: Path) -> None:
    """The two ranks of one column get batches of different sizes: both refuse before training."""
    torch.manual_seed(0)
    engine = pb.distribute(FanInToy(), loss_fn, placement="index", verbose=False)
    batch = synthetic_batch(0, batch=8 if dist.get_rank() == 0 else 6)
    try:
        engine.train_step(batch)
        message = "trained"
    except pb.FanInError as e:
        message = str(e)
    (folder / f"rank{dist.get_rank()}.txt").write_text(message)


RANK_TASKS = {1: ("toy_task",), 2: ("toy_task", "column_sizes_task"), 3: ("toy_task",)}


@pytest.mark.parametrize("layout", LAYOUTS, ids=[x[0] for x in LAYOUTS])
def test_distributed_training_equals_one_process(rank_job, layout: tuple) -> None:  # noqa: ANN001
    name, world, placement, _ = layout
    got = torch.load(rank_job(world, "tests.test_api:toy_task") / f"{name}.pt", weights_only=False)
    assert_same_training(got["state"], got["losses"])
    assert len(got["layout"]) == world and sorted(i for held in got["layout"] for i in held) == [0, 1, 2]
    model = FanInToy()
    model.load_state_dict(got["state"])
    batch = synthetic_batch(0)
    with torch.no_grad():  # the prediction of the trained parameters, as one process computes it
        want = model.fuse([call_branch(b, x) for b, x in zip(model.branches, model.branch_inputs(batch),
                                                            strict=True)], batch)
    torch.testing.assert_close(got["pred"], want, rtol=0, atol=1e-5)
    if placement == "auto" and world == 2:
        assert got["layout"] == [[1, 2], [0]]  # the dominant front camera alone on a rank
    if placement == "auto" and world == 3:
        assert sorted(map(tuple, got["layout"])) == [(0,), (1,), (2,)]
    if name == "W=3 dedicated fusion":
        assert got["layout"] == [[], [1, 2], [0]]


def test_without_a_process_group_the_same_script_trains_the_same() -> None:
    assert not dist.is_initialized()
    engine, losses = train(STEPS, "auto", lr=LR, verbose=False)
    assert engine.world_size == 1 and engine.layout == [[0, 1, 2]]
    assert (engine.dp_size, engine.dp_rank) == (1, 0)
    assert_same_training(engine.full_state_dict(), losses)
    assert engine.predict(synthetic_batch(0)).shape == (16, 2)


def test_ranks_of_a_column_with_different_batch_sizes_refuse(rank_job) -> None:  # noqa: ANN001
    folder = rank_job(2, "tests.test_api:column_sizes_task")
    for rank in range(2):
        text = (folder / f"rank{rank}.txt").read_text()
        assert "different sizes [6, 8]" in text and "\n" not in text, text


@pytest.mark.timeout(180)
def test_torchrun_two_ranks_trains_the_example_like_one_process(tmp_path: Path) -> None:
    out = tmp_path / "toy.pt"
    env = {**subprocess_env(), "PARALLELNET_CORES": "2"}  # one thread a rank, as the reference
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "--monitor-interval", "0.2", str(ROOT / "examples" / "fanin_toy.py"), "--steps", str(STEPS),
           "--out", str(out)]
    proc = run_command(cmd, 150, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("placed by measured cost") == 1  # printed once, by rank 0
    got = torch.load(out, weights_only=True)
    assert got["layout"] == [[1, 2], [0]]
    assert_same_training(got["state"], got["losses"])


# ------------------------------------------------------------------------------ bad input, one line each
class NoBranches(nn.Module):
    def fuse(self, outputs: list, batch: dict) -> Tensor:  # pragma: no cover - never reached
        return outputs[0]


class Broken(FanInToy):
    """The toy with one thing wrong, chosen by ``what``."""

    def __init__(self, what: str) -> None:
        super().__init__()
        self.what = what

    def branch_inputs(self, batch: dict) -> list:
        inputs = super().branch_inputs(batch)
        return inputs[:2] if self.what == "length" else inputs

    def forward_hook(self) -> None:
        if self.what == "integer":
            self.branches[2].register_forward_hook(lambda m, i, o: o.long())
        if self.what == "batch-last":
            self.branches[2].register_forward_hook(lambda m, i, o: o.t())


@pytest.mark.parametrize(("what", "match"), [
    ("length", "branch_inputs\\(batch\\) returned 2 inputs for 3 branches"),
    ("integer", "branch 2 returned a torch.int64 tensor"),
    ("batch-last", "branch 2 returned shape \\(8, 2\\) for a batch of 2: every output tensor must have the "
                   "batch dimension first"),
])
def test_bad_model_or_output_is_refused_with_one_line(what: str, match: str) -> None:
    model = Broken(what)
    model.forward_hook()
    before = [p.detach().clone() for p in model.parameters()]
    engine = pb.distribute(model, loss_fn, placement="index", verbose=False)
    with pytest.raises(pb.FanInError, match=match) as info:
        engine.train_step(synthetic_batch(0))
    assert "\n" not in str(info.value)
    assert all(torch.equal(a, p) and p.grad is None for a, p in zip(before, model.parameters(), strict=True))


def test_model_without_branches_and_placements_that_do_not_fit_are_refused() -> None:
    with pytest.raises(pb.FanInError, match="NoBranches has no branches: give it `self.branches"):
        pb.distribute(NoBranches(), loss_fn)
    with pytest.raises(pb.PlacementError, match=r"placement \[\[0\], \[1, 2\]\] needs a multiple of 2 ranks, "
                                                 "not 1") as info:
        pb.distribute(FanInToy(), loss_fn, placement=[[0], [1, 2]])
    assert "\n" not in str(info.value)
    with pytest.raises(pb.PlacementError, match="cannot place 3 branches on 1 rank with dp=2. Layouts that"):
        pb.distribute(FanInToy(), loss_fn, placement="index", dp=2)
    with pytest.raises(pb.PlacementError, match="placement='fastest': give 'auto', 'index' or a list"):
        pb.distribute(FanInToy(), loss_fn, placement="fastest")


def test_cost_placement_minimises_the_slowest_rank() -> None:
    # a dominant branch alone; the fusion's cost counts on row 0, so the rest go there only if they fit
    assert assign_rows([10.0, 1.0, 1.0], 0.5, 2) == [(1, 2), (0,)]
    assert assign_rows([4.0, 3.0, 3.0, 2.0], 0.0, 2) == [(0, 3), (1, 2)]  # 6 / 6, where LPT gives 7 / 5
    assert assign_rows([1.0, 1.0, 1.0, 1.0], 2.0, 2) == [(0,), (1, 2, 3)]  # the fusion is a branch's worth x2
    assert assign_rows([5.0, 1.0, 1.0], 0.0, 2, dedicated_fusion=True) == [(0,), (1, 2)]
