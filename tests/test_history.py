"""The history branch (the agent's past as a vector) and ``model.state_history``, on the mini world.

The index stores each agent's last 2 s (the devkit's ``get_past_for_agent`` in the agent frame, with the
relative heading) beside its state; the dataset appends it to the state vector without drawing anything;
ParallelNet's ``history`` branch reads it, through the fan-in like every branch, and MTP / CoverNet take it
beside their state with ``model.state_history``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.distributed as dist

from data.dataset import PredictionDataset
from data.index import HISTORY_STEPS, SampleIndex
from fusion.losses import LossConfig
from launch.config import load_config
from launch.training.trainer import train
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.config import ModelConfig
from parallel_backbones.engine import LocalEngine, ModelLoss
from parallel_backbones.model import ParallelNet, build_model
from parallel_backbones.placement import Placement
from parallel_backbones.runner import FanInEngine
from tests.settings import MINI_VERSION

TINY = ModelConfig(branch_layers=["agents", "history"], num_modes=3, num_branch_modes=2, image_size=32,
                   width_mult=0.25, hidden=16, fusion_dim=16, fusion_heads=2, fusion_layers=1)


def _index(cache: Path) -> SampleIndex:
    return SampleIndex.load(cache / "mini_val" / "index.npz")


def test_the_index_holds_each_agents_past_in_its_own_frame(quick_cache: Path, mini_world: Path) -> None:
    from data.nuscenes_io import open_nuscenes

    index = _index(quick_cache)
    assert index.past.shape == (len(index), HISTORY_STEPS, 3) and index.meta["past"] is True
    _, helper = open_nuscenes(mini_world, MINI_VERSION)
    for i in (0, len(index) // 2, len(index) - 1):  # exactly the devkit's positions
        xy = helper.get_past_for_agent(str(index.instance_tokens[i]), str(index.sample_tokens[i]), 2.0,
                                       in_agent_frame=True)
        k = len(xy)
        np.testing.assert_allclose(index.past[i, :k, :2], xy, atol=1e-5)
        assert index.past_valid[i, :k].all() and not index.past_valid[i, k:].any()
    moving = index.past_valid[:, 0] & index.state_valid[:, 0] & (index.state[:, 0] > 1.0)
    assert moving.sum() > 10
    # the newest past position is half a second of the agent's speed behind it (+y is its heading)
    dist_back = np.linalg.norm(index.past[moving, 0, :2], axis=1)
    np.testing.assert_allclose(dist_back / index.state[moving, 0], 0.5, rtol=1e-3)
    assert (index.past[moving, 0, 1] < 0).all() and (np.abs(index.past[:, :, 2]) <= np.pi).all()


def test_the_dataset_appends_the_past_to_the_state_and_draws_no_image_for_it(quick_cache: Path) -> None:
    index = _index(quick_cache)
    ds = PredictionDataset(index, ["agents", "history"], cache=quick_cache / "mini_val")
    item = ds[3]
    assert item["images"].shape[0] == 1 and item["state"].shape == (3 + 4 * HISTORY_STEPS,)
    past = item["state"][3:].reshape(HISTORY_STEPS, 4)
    torch.testing.assert_close(past[:, :3], torch.from_numpy(index.past[3]))
    assert past[:, 3].tolist() == index.past_valid[3].astype(float).tolist()
    only = PredictionDataset(index, ["history"], cache=quick_cache / "mini_val")[3]
    assert only["images"].shape == (0, 3, *ds.image_size)
    assert PredictionDataset(index, ["agents"], cache=quick_cache / "mini_val")[3]["state"].shape == (3,)
    old = dataclasses.replace(index, past=None, past_valid=None)  # an index written before the past
    with pytest.raises(ValueError, match="built before the agents' past was stored; rebuild it"):
        PredictionDataset(old, ["agents", "history"], cache=quick_cache / "mini_val")


def _batch(step: int, n: int = 6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(50 + step)
    return (torch.randint(0, 256, (n, 1, 3, 32, 32), generator=g, dtype=torch.uint8),
            torch.randn(n, TINY.state_dim, generator=g), torch.cumsum(torch.randn(n, 12, 2, generator=g), 1))


def _sgd_steps(engine: object, params: list[torch.nn.Parameter]) -> list[float]:
    opt = torch.optim.SGD(params, lr=0.01)
    losses = []
    for step in range(2):
        losses.append(engine.train_step(*_batch(step))["loss"])  # type: ignore[attr-defined]
        opt.step()
        opt.zero_grad()
    return losses


def fan_in_history_task(folder: Path) -> None:
    """The history branch alone on rank 1, the raster branch and the fusion on rank 0: two SGD steps."""
    torch.manual_seed(0)
    placement = Placement.from_world(2, dist.get_world_size())
    role = placement.role_from_mesh(placement.build_mesh("cpu"))
    engine = FanInEngine(ParallelNet(TINY), placement, role, ModelLoss(LossConfig()).fan_in,
                         torch.device("cpu"))
    losses = _sgd_steps(engine, engine.parameters())
    torch.save({"losses": losses, "params": {n: p.detach() for n, p in engine.named_parameters()}},
               folder / f"rank{role.rank}.pt")


RANK_TASKS = {2: ("fan_in_history_task",)}


def test_the_history_branch_trains_through_the_fan_in_like_one_process(rank_job) -> None:  # noqa: ANN001
    folder = rank_job(2, "tests.test_history:fan_in_history_task")
    got = [torch.load(folder / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert all(k.startswith("branches.1.") for k in got[1]["params"])  # the history branch on rank 1
    torch.manual_seed(0)
    model = ParallelNet(TINY)
    init = {k: v.detach().clone() for k, v in model.named_parameters()}
    ref_losses = _sgd_steps(LocalEngine(model, ModelLoss(LossConfig()), torch.device("cpu")),
                            list(model.parameters()))
    assert got[0]["losses"] == pytest.approx(ref_losses, rel=1e-5) and got[1]["losses"] == got[0]["losses"]
    params = {**got[0]["params"], **got[1]["params"]}
    for group in ("branches.0.", "branches.1.", "fusion."):
        keys = [k for k in init if k.startswith(group)]
        want = torch.cat([(dict(model.named_parameters())[k].detach() - init[k]).flatten() for k in keys])
        have = torch.cat([(params[k] - init[k]).flatten() for k in keys])
        assert want.norm() > 0 and float((have - want).norm() / want.norm()) < 1e-3, group


def test_state_history_gives_the_baselines_the_past_beside_their_state() -> None:
    cfg = ModelConfig(arch="mtp", branch_layers=["drivable+lane+agents"], state_history=True, num_modes=3,
                      image_size=32, width_mult=0.25, hidden=16)
    cfg.validate()
    plain = build_model(dataclasses.replace(cfg, state_history=False))
    mtp = build_model(cfg)
    assert mtp.mtp.fc1.in_features == plain.mtp.fc1.in_features + 4 * HISTORY_STEPS
    images, state, _ = _batch(0)
    assert mtp(images, state)[0].shape == (6, 3, 12, 2)
    for bad, match in ((["agents", "history", "history"], "give 'history' at most once"),
                       (["history"], "beside at least one raster layer")):
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(TINY, branch_layers=bad).validate()
    with pytest.raises(ValueError, match="has no history branch; give it the past beside its state with"):
        dataclasses.replace(cfg, branch_layers=["agents", "history"]).validate()


@pytest.mark.timeout(300)
def test_the_trainer_runs_the_history_branch_on_a_rank_of_its_own(mini_world: Path, quick_cache: Path,
                                                                 tmp_path: Path) -> None:
    """``train --nproc 2`` with ``model.branch_layers = ["agents", "history"]``: rank 1 holds only the
    history branch, so its dataset draws no image."""
    sets = [f"data.dataroot={json.dumps(str(mini_world))}", f"data.version={json.dumps(MINI_VERSION)}",
            f"data.cache={json.dumps(str(quick_cache))}", 'data.train_split="mini_val"',
            'data.val_split="mini_val"', 'model.branch_layers=["agents", "history"]', "train.epochs=1"]
    result = train(load_config("tiny", sets), tmp_path / "run", nproc=2)
    assert result is not None and np.isfinite(result.best_value)
    state = read_checkpoint(tmp_path / "run" / "last.pt")["model"]
    assert any(k.startswith("branches.1.encoder.") for k in state)


def test_the_benchmarks_cost_a_history_branch_by_its_own_input() -> None:
    """``launch.benchmarks.costs`` calls each branch with the model's ``branch_inputs`` (the history branch
    has no image plane): it measures every branch, and the vector branch costs far less than a CNN."""
    from launch.benchmarks.costs import measure_costs

    cfg = load_config("tiny", ['model.branch_layers=["history", "agents", "drivable"]'])
    costs = measure_costs(cfg, 4, 1, 3)
    history, agents, drivable = (b["fwd_bwd_s"]["B"] for b in costs["branches"])
    assert len(costs["branches"]) == 3 and 0 < history < min(agents, drivable)
