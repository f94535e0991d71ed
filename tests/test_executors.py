"""Branch executors on CPU: ``batched`` (vmap over stacked parameters) computes what ``sequential`` does,
in eval and training mode (outputs, gradients, BatchNorm running statistics, an optimizer step); ``auto``
and ``streams`` resolve to ``sequential`` here; the settings round-trip through the config and old
checkpoints/configs without them still load."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import pytest
import torch
from torch import nn

from launch.config import ConfigError, load_config, save_config
from launch.training.gpu import autocast_context, prepare_model
from parallel_backbones.branch import Branch
from parallel_backbones.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    check_arch,
    make_checkpoint,
    read_checkpoint,
)
from parallel_backbones.executors import (
    ExecutorError,
    resolve_executor,
    run_batched,
    run_branches,
    run_sequential,
)
from parallel_backbones.model import ModelConfig, ParallelNet

torch.set_num_threads(1)
N, B, S = 3, 4, 64


def tiny_branches(dtype: torch.dtype = torch.float32, seed: int = 0) -> nn.ModuleList:
    torch.manual_seed(seed)
    return nn.ModuleList(Branch(2, 0.25, 16, traj_scale=10.0) for _ in range(N)).to(dtype)


def tiny_data(dtype: torch.dtype = torch.float32, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (B, N, 3, S, S), generator=g, dtype=torch.uint8)
    if dtype != torch.float32:  # uint8 becomes float32 inside the branch: give float64 images in [0, 1]
        images = images.to(dtype) / 255
    return images, torch.randn(B, 3, generator=g).to(dtype)


def _grads(m: nn.Module) -> dict[str, torch.Tensor]:
    return {k: p.grad.clone() for k, p in m.named_parameters()}


def _backward(outs: list) -> None:
    torch.autograd.backward([sum((t * (1 + i)).sum() for i, t in enumerate(o)) for o in outs])


def test_batched_equals_sequential_in_eval_mode_outputs_and_gradients() -> None:
    ref = tiny_branches().eval()
    bat = copy.deepcopy(ref)
    images, state = tiny_data()
    a, b = run_sequential(ref, images, state), run_batched(bat, images, state)
    for x, y in zip(a, b, strict=True):
        for tx, ty in zip(x, y, strict=True):
            assert tx.shape == ty.shape
            torch.testing.assert_close(ty, tx, rtol=1e-5, atol=1e-5)
    _backward(a)
    _backward(b)
    ga, gb = _grads(ref), _grads(bat)
    assert ga.keys() == gb.keys()
    for k in ga:  # gradients reach every branch's own parameters
        torch.testing.assert_close(gb[k], ga[k], rtol=1e-5, atol=1e-5, msg=k)


def test_batched_equals_sequential_in_training_mode_with_batchnorm_statistics() -> None:
    # float64: BatchNorm over a 4-sample batch amplifies float32 rounding; the computation itself is the same
    ref = tiny_branches(torch.float64).train()
    bat = copy.deepcopy(ref)
    images, state = tiny_data(torch.float64)
    for step in range(2):  # two steps: running statistics accumulate
        a = run_sequential(ref, images + step * 0.01, state)
        b = run_batched(bat, images + step * 0.01, state)
        for x, y in zip(a, b, strict=True):
            for tx, ty in zip(x, y, strict=True):
                torch.testing.assert_close(ty, tx, rtol=1e-10, atol=1e-10)
        _backward(a)
        _backward(b)
    ga, gb = _grads(ref), _grads(bat)
    for k in ga:
        torch.testing.assert_close(gb[k], ga[k], rtol=1e-8, atol=1e-8, msg=k)
    bufs_a, bufs_b = dict(ref.named_buffers()), dict(bat.named_buffers())
    moved = 0
    for k, v in bufs_a.items():
        torch.testing.assert_close(bufs_b[k], v, rtol=1e-10, atol=1e-10, msg=k)
        moved += int("running_mean" in k and bool(v.abs().sum() > 0))
    assert moved > 0  # the statistics were really updated (not frozen as replace_all_batch_norm_modules_)
    assert int(bufs_b["0.backbone.features.0.1.num_batches_tracked"]) == 2


def _net(executor: str) -> ParallelNet:
    torch.manual_seed(0)
    cfg = ModelConfig(branch_layers=["drivable", "lane", "agents"], num_modes=3, num_branch_modes=2,
                      image_size=S, width_mult=0.25, hidden=16, fusion_dim=16, fusion_heads=2)
    return ParallelNet(cfg, branch_executor=executor).double()


def test_parallelnet_setting_selects_the_executor_and_trains_the_same() -> None:
    nets = {e: _net(e) for e in ("sequential", "batched")}
    images, state = tiny_data(torch.float64)
    target = torch.cumsum(torch.randn(B, 12, 2, generator=torch.Generator().manual_seed(3),
                                      dtype=torch.float64), 1)
    for net in nets.values():
        opt = torch.optim.Adam(net.parameters(), lr=1e-3)
        for _ in range(2):
            opt.zero_grad()
            traj, logits, hyps = net.forward_with_hypotheses(images, state)
            assert len(hyps) == N and traj.shape == (B, 3, 12, 2)
            ((traj - target[:, None]).pow(2).mean() + logits.pow(2).mean()).backward()
            opt.step()
    sd_a, sd_b = nets["sequential"].state_dict(), nets["batched"].state_dict()
    for k in sd_a:
        torch.testing.assert_close(sd_b[k], sd_a[k], rtol=1e-8, atol=1e-8, msg=k)
    # the state_dict layout does not depend on the executor (checkpoints load across executors)
    assert sd_a.keys() == sd_b.keys()


def test_different_branch_architectures_are_refused_by_batched() -> None:
    branches = nn.ModuleList([Branch(2, 0.25, 16), Branch(3, 0.25, 16)])
    images, state = torch.zeros(2, 2, 3, 32, 32, dtype=torch.uint8), torch.zeros(2, 3)
    with pytest.raises(ExecutorError, match="one architecture"):
        run_batched(branches, images, state)
    assert len(run_branches(branches, images, state, "sequential")) == 2
    with pytest.raises(ValueError, match=r"\[B, 2, 3, H, W\]"):
        run_batched(branches, images[:, :1], state)


def test_auto_and_streams_resolve_to_sequential_on_cpu() -> None:
    assert resolve_executor("auto", "cpu") == "sequential"
    assert resolve_executor("streams", torch.device("cpu")) == "sequential"
    assert resolve_executor("batched", "cpu") == "batched"
    assert resolve_executor("auto", "cuda") == "sequential"  # until a GPU run measures batched (docs/gpu.md)
    with pytest.raises(ExecutorError, match="choose one of"):
        resolve_executor("threads", "cpu")


def test_settings_round_trip_through_the_config(tmp_path: Path) -> None:
    cfg = load_config("quick", ["gpu.branch_executor=streams", "gpu.autocast=bf16", "gpu.compile=true",
                                "gpu.channels_last=off"])
    save_config(cfg, tmp_path / "config.toml")
    back = load_config(str(tmp_path / "config.toml"))
    assert back.gpu.branch_executor == "streams"
    assert dataclasses.asdict(back.gpu) == dataclasses.asdict(cfg.gpu)
    # an older config.toml without the new keys loads with the defaults
    old = "\n".join(ln for ln in (tmp_path / "config.toml").read_text().splitlines()
                    if not ln.startswith(("branch_executor", "channels_last", "autocast", "compile",
                                          "cudnn")))
    (tmp_path / "old.toml").write_text(old.replace("[gpu]", "").replace('autocast = "bf16"', ""))
    prev = load_config(str(tmp_path / "old.toml"))
    assert prev.gpu.branch_executor == "auto" and prev.gpu.autocast == "off" and not prev.gpu.compile
    # a config.toml from before the executor left [model] loads with it in [gpu]
    (tmp_path / "moved.toml").write_text(old.replace("[model]\n", '[model]\nbranch_executor = "batched"\n'))
    moved = load_config(str(tmp_path / "moved.toml"))
    assert moved.gpu.branch_executor == "batched" and "branch_executor" not in dataclasses.asdict(moved.model)
    with pytest.raises(ConfigError, match="now gpu.branch_executor and both are given"):
        load_config(str(tmp_path / "config.toml"), ["model.branch_executor=sequential"])
    for bad, match in (("gpu.branch_executor=threads", "branch_executor"), ("gpu.autocast=fp16", "bf16"),
                       ("gpu.channels_last=yes", "channels_last")):
        with pytest.raises(ConfigError, match=match):
            load_config("quick", [bad])


def test_checkpoints_from_before_the_executor_moved_load(tmp_path: Path) -> None:
    arch = dataclasses.asdict(ModelConfig(image_size=64))
    assert "branch_executor" not in arch
    model = nn.Linear(2, 2)
    old = make_checkpoint(model, {**arch, "branch_executor": "batched"})  # an older version's
    atomic_torch_save(old, tmp_path / "old.pt")
    ckpt = read_checkpoint(tmp_path / "old.pt")
    assert ckpt["arch"] == arch
    check_arch(ckpt["arch"], arch)
    with pytest.raises(CheckpointError, match="hidden"):
        check_arch({**arch, "hidden": 8}, arch)



def test_gpu_settings_are_no_ops_on_cpu_by_default_and_bf16_autocast_is_close() -> None:
    cfg = load_config("quick")
    net = _net("sequential").float().eval()
    same = prepare_model(net, cfg.gpu, torch.device("cpu"))
    assert same is net and net.branches[0].backbone.features[0][0].weight.is_contiguous()
    images, state = tiny_data()
    with torch.no_grad():
        ref, _ = net(images, state)
        with autocast_context(dataclasses.replace(cfg.gpu, autocast="bf16"), torch.device("cpu")):
            low, _ = net(images, state)
    assert torch.isfinite(low).all()
    assert (low.float() - ref).norm() / ref.norm() < 0.1
