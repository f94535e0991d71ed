"""Tests that need CUDA (run by ``launch/gpu_check.sh``); every one skips cleanly without a GPU.

- the three branch executors agree on CUDA (eval and training mode, gradients);
- bf16 autocast and channels_last give finite outputs close to fp32;
- ``torch.compile`` (``gpu.compile``) matches eager;
- one GPU: the trainer (what ``torchrun --nproc_per_node 1`` and ``parallelnet train`` run there) with a
  branch a CUDA stream, bf16 autocast and channels_last trains what the sequential executor trains, close
  to fp32; a 1-rank NCCL fan-in engine gives the single-process outputs;
- the NCCL fan-in runner (2 ranks) gives the single-process outputs (needs >= 2 GPUs);
- the runner's training step on one GPU: 2 and 4 gloo ranks sharing it (messages staged through pinned
  CPU buffers, every one checked by ``tests/message_contract.py``) train what one process trains, in fp32
  and bf16; a 1-rank NCCL step with gradient clipping and the checkpoint gather equals one process; a
  ``last.pt`` written with 4 visible GPUs (one CUDA RNG state a device) resumes here.

``PARALLELNET_GPU_TEST_DEVICE=cpu`` runs the one-device tests on the CPU (streams fall back to sequential,
NCCL to gloo): a check of the tests themselves where no GPU is at hand.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from launch.settings import GpuConfig
from launch.training.gpu import StepTimer, autocast_context, prepare_model
from parallel_backbones.executors import run_branches
from parallel_backbones.model import ModelConfig, ParallelNet

# PARALLELNET_GPU_TEST_DEVICE=cpu dry-runs the single-GPU tests on the CPU (a check of the tests themselves)
DEVICE = torch.device(os.environ.get("PARALLELNET_GPU_TEST_DEVICE", "cuda"))
CUDA = torch.cuda.is_available()
pytestmark = pytest.mark.skipif(DEVICE.type == "cuda" and not CUDA,
                                reason="needs a CUDA device (run launch/gpu_check.sh on a GPU)")
B, S = 8, 128
LAYERS = ["drivable+lane", "lane+agents", "drivable", "agents"]


def _cfg(**kw: object) -> ModelConfig:
    base = dict(branch_layers=LAYERS, num_modes=6, num_branch_modes=4, image_size=S, width_mult=0.5,
                hidden=64, fusion_dim=32, fusion_heads=2)
    base.update(kw)
    return ModelConfig(**base)  # type: ignore[arg-type]


def _net(branch_executor: str = "auto", **kw: object) -> ParallelNet:
    torch.manual_seed(0)
    return ParallelNet(_cfg(**kw), branch_executor=branch_executor).to(DEVICE)


def _data(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (B, len(LAYERS), 3, S, S), generator=g, dtype=torch.uint8)
    return images.to(DEVICE), torch.randn(B, 3, generator=g).to(DEVICE)


@contextlib.contextmanager
def _process_settings() -> Iterator[None]:
    """Strict float32 (no TF32) inside, and the process-wide cuDNN settings as they were after it: the
    trainer's ``prepare_device`` turns ``cudnn.benchmark`` on for the whole process, which would give every
    later reference other kernels than the ranks it is compared with."""
    b = torch.backends
    old = b.cuda.matmul.allow_tf32, b.cudnn.allow_tf32, b.cudnn.benchmark, b.cudnn.deterministic
    b.cuda.matmul.allow_tf32 = b.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        b.cuda.matmul.allow_tf32, b.cudnn.allow_tf32, b.cudnn.benchmark, b.cudnn.deterministic = old


@pytest.fixture(autouse=True)
def _exact_fp32() -> Iterator[None]:
    with _process_settings():
        yield


def test_each_test_restores_the_process_wide_cudnn_settings() -> None:
    """Guard for the fixture above: what the trainer sets for the process in one test is undone after it."""
    from launch.training.gpu import prepare_device

    before = torch.backends.cudnn.benchmark
    with _process_settings():
        prepare_device(GpuConfig(cudnn_benchmark=not before), torch.device("cuda"))  # what train() does
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
    assert torch.backends.cudnn.benchmark == before


def _strict_fp32() -> None:
    """No TF32 in a rank (a spawned process starts with torch's defaults), as in the test process."""
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False


def _group_update_errors(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor],
                         init: dict[str, torch.Tensor]) -> dict[str, tuple[float, float]]:
    """Each parameter group (every branch, the fusion): (|got update - want update| / |want update|,
    |want update| / |init|), the updates ``x - init``; what training changed, not where it ended."""
    out = {}
    groups: dict[str, list[str]] = {}
    for n in sorted(want):
        groups.setdefault(".".join(n.split(".")[:2]) if n.startswith("branches.") else n.split(".")[0],
                          []).append(n)
    for group, names in groups.items():
        a, b, c = (torch.cat([x[n].flatten().double().cpu() for n in names]) for x in (got, want, init))
        out[group] = (float(((a - c) - (b - c)).norm() / (b - c).norm()), float((b - c).norm() / c.norm()))
    return out


@pytest.mark.timeout(120)
@pytest.mark.parametrize("training", [False, True])
def test_executors_agree_on_cuda(training: bool) -> None:
    # float64: the executors must compute the same thing (float32 rounding of grouped vs separate
    # convolutions, amplified through a random-init MobileNetV2, reaches 1e-3 in some gradients)
    ref = _net().double().train(training)
    images, state = _data()
    images, state = images.double() / 255, state.double()
    results = {}
    for name in ("sequential", "streams", "batched"):
        net = copy.deepcopy(ref)
        outs = run_branches(net.branches, images, state, name)
        torch.autograd.backward([o.trajectories.sum() + o.logits.sum() for o in outs])
        results[name] = (outs, {k: p.grad for k, p in net.branches.named_parameters()},
                         {k: b.clone() for k, b in net.branches.named_buffers()})
    outs0, grads0, bufs0 = results["sequential"]
    tol = dict(rtol=1e-7, atol=1e-7)
    for name in ("streams", "batched"):
        outs, grads, bufs = results[name]
        for a, b in zip(outs0, outs, strict=True):
            for ta, tb in zip(a, b, strict=True):
                torch.testing.assert_close(tb, ta, **tol, msg=name)
        for k in grads0:
            scale = grads0[k].abs().max().clamp_min(1.0)
            torch.testing.assert_close(grads[k] / scale, grads0[k] / scale, **tol, msg=f"{name} {k}")
        for k in bufs0:
            torch.testing.assert_close(bufs[k], bufs0[k], **tol, msg=f"{name} {k}")


@pytest.mark.timeout(60)
def test_executors_float32_outputs_close_on_cuda() -> None:
    net = _net().eval()
    images, state = _data()
    with torch.no_grad():
        outs = {name: run_branches(net.branches, images, state, name)
                for name in ("sequential", "streams", "batched")}
    for name in ("streams", "batched"):
        for a, b in zip(outs["sequential"], outs[name], strict=True):
            for ta, tb in zip(a, b, strict=True):
                torch.testing.assert_close(tb, ta, rtol=1e-3, atol=1e-3, msg=name)


@pytest.mark.timeout(120)
def test_bf16_autocast_and_channels_last_are_finite_and_close_to_fp32() -> None:
    device = DEVICE
    images, state = _data()
    ref_net = _net().eval()
    with torch.no_grad():
        ref, _ = ref_net(images, state)
    for gpu in (GpuConfig(channels_last="on"), GpuConfig(channels_last="on", autocast="bf16"),
                GpuConfig(autocast="bf16")):
        net = prepare_model(copy.deepcopy(ref_net), gpu, device)
        if gpu.channels_last == "on":
            w = net.branches[0].backbone.features[0][0].weight
            assert w.is_contiguous(memory_format=torch.channels_last)
        with torch.no_grad(), autocast_context(gpu, device):
            out, logits = net(images, state)
        assert torch.isfinite(out).all() and torch.isfinite(logits).all()
        rel = float((out.float() - ref).norm() / ref.norm())
        assert rel < (5e-2 if gpu.autocast == "bf16" else 1e-4), (dataclasses.asdict(gpu), rel)


@pytest.mark.timeout(170)
@pytest.mark.parametrize("executor", ["batched"])  # auto's CUDA choice; sequential compiles too (CPU-checked)
def test_compile_matches_eager(executor: str) -> None:
    device = DEVICE
    images, state = _data()
    eager = _net(branch_executor=executor).eval()
    compiled = prepare_model(copy.deepcopy(eager), GpuConfig(compile=True), device)
    assert isinstance(compiled, ParallelNet)
    with torch.no_grad():
        a, la = eager(images, state)
        b, lb = compiled(images, state)
    torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-3)
    torch.testing.assert_close(lb, la, rtol=1e-3, atol=1e-3)
    assert StepTimer(device).time(lambda: compiled(images, state)) > 0


class _Scenes(torch.utils.data.Dataset):
    """In-memory items with the ``PredictionDataset`` layout (images uint8 [N, 3, S, S], state, target)."""

    def __init__(self, n: int, seed: int) -> None:
        g = torch.Generator().manual_seed(seed)
        self.images = torch.randint(0, 256, (n, len(LAYERS), 3, S, S), generator=g, dtype=torch.uint8)
        self.state = torch.randn(n, 3, generator=g)
        self.target = torch.cumsum(torch.randn(n, 12, 2, generator=g), dim=1)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict:
        valid = torch.ones(3, dtype=torch.bool)
        return {"images": self.images[i], "state": self.state[i], "state_valid": valid,
                "target": self.target[i], "instance_token": f"i{i}", "sample_token": f"s{i}"}


def _train_one_device(tmp: Path, executor: str, autocast: str) -> list[float]:
    """``launch.training.trainer.train`` on ``DEVICE`` (2 epochs of 2 steps), channels_last on; the logged
    losses."""
    import json

    from launch.config import load_config
    from launch.training.trainer import train

    cfg = load_config("quick", [
        f"raster.image_size={S}", "model.width_mult=0.5", "model.hidden=64", "model.fusion_dim=32",
        "model.fusion_heads=2", "model.num_modes=6", "model.num_branch_modes=4",
        f"model.branch_executor={executor}", f"gpu.autocast={autocast}", "gpu.channels_last=on",
        "train.batch_size=8", "train.epochs=2", "train.log_every=1", "train.progress=false",
        f"train.device={DEVICE.type}", "optim.lr=1e-3",
    ])
    out = tmp / f"{executor}-{autocast}"
    train(cfg, out, _Scenes(16, 0), _Scenes(8, 1))
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r["kind"] == "train"]


@pytest.mark.timeout(300)
def test_one_gpu_training_with_a_stream_a_branch_bf16_and_channels_last(tmp_path: Path) -> None:
    from parallel_backbones import executors

    executors._STREAMS.clear()
    streams = _train_one_device(tmp_path, "streams", "bf16")
    if DEVICE.type == "cuda":  # the side streams really ran (off CUDA, streams fall back to sequential)
        assert len(executors._STREAMS[(torch.cuda.current_device(), len(LAYERS))]) == len(LAYERS)
    sequential = _train_one_device(tmp_path, "sequential", "bf16")
    fp32 = _train_one_device(tmp_path, "sequential", "off")
    assert len(streams) == len(sequential) == len(fp32) == 4
    assert all(torch.isfinite(torch.tensor(streams)))
    # the streams only schedule the same kernels differently
    torch.testing.assert_close(torch.tensor(streams), torch.tensor(sequential), rtol=1e-3, atol=1e-3)
    # bf16 autocast: the first loss (same weights, same batch) within bf16 rounding of fp32
    assert abs(streams[0] - fp32[0]) / abs(fp32[0]) < 5e-2, (streams[0], fp32[0])
    assert streams[-1] < streams[0] * 1.5, "bf16 training diverged"


def _nccl_worker(out_dir: str) -> None:
    from parallel_backbones.distributed import init_distributed, shutdown_distributed
    from parallel_backbones.placement import Placement
    from parallel_backbones.runner import FanInEngine

    env = init_distributed(timeout_s=60.0, device=DEVICE.type)
    try:
        _strict_fp32()  # the reference in the test process runs without TF32 (the fixture above)
        placement = Placement.from_world(len(LAYERS), env.world_size)
        role = placement.role_from_mesh(placement.build_mesh(DEVICE.type))
        torch.manual_seed(0)
        engine = FanInEngine(ParallelNet(_cfg()), placement, role, None, env.device).eval()
        images, state = (t.cpu() for t in _data())
        out = engine.infer(images, state)
        if out is not None:
            torch.save({"traj": out[0].cpu(), "logits": out[1].cpu()}, Path(out_dir) / "infer.pt")
        torch.distributed.barrier()
    finally:
        shutdown_distributed()


@pytest.mark.timeout(180)
@pytest.mark.parametrize("ranks", [
    1,  # one GPU: the NCCL fan-in engine with every branch and the fusion on it
    pytest.param(2, marks=pytest.mark.skipif(DEVICE.type == "cuda" and torch.cuda.device_count() < 2,
                                             reason="a 2-rank NCCL run needs >= 2 GPUs")),
])
def test_nccl_inference_matches_single_process(tmp_path: Path, ranks: int) -> None:
    from parallel_backbones.distributed import launch

    launch(_nccl_worker, ranks, (str(tmp_path),), join_timeout_s=150)
    got = torch.load(tmp_path / "infer.pt", weights_only=True)
    net = _net().eval()
    with torch.no_grad():
        traj, logits = net(*_data())
    torch.testing.assert_close(got["traj"], traj.cpu(), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(got["logits"], logits.cpu(), rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------ the runner on one GPU (gpu_check.sh)
def _shared_worker(out_dir: str, autocast: str) -> None:
    """One of several ranks sharing ``DEVICE`` (gloo, messages staged through pinned CPU buffers on CUDA):
    two training steps of the fan-in, every message recorded for the contract check."""
    from parallel_backbones.distributed import init_distributed, shutdown_distributed
    from parallel_backbones.placement import Placement
    from parallel_backbones.runner import FanInEngine
    from tests.message_contract import recording

    env = init_distributed(timeout_s=60.0, device=DEVICE.type, backend="gloo")
    try:
        _strict_fp32()
        placement = Placement.from_world(len(LAYERS), env.world_size)
        role = placement.role_from_mesh(placement.build_mesh("cpu"))
        torch.manual_seed(0)
        model = ParallelNet(_cfg(fusion_decoder="select")).to(env.device)
        gpu = GpuConfig(autocast=autocast)
        engine = FanInEngine(model, placement, role, _loss().fan_in, env.device,
                             autocast=lambda: autocast_context(gpu, env.device))
        opt = torch.optim.SGD(engine.parameters(), lr=SHARED_LR)
        losses = []
        with recording(Path(out_dir) / "messages"):
            for step in range(2):
                images, state = _data(step)
                opt.zero_grad()
                losses.append(engine.train_step(images.cpu(), state.cpu(), _target(step))["loss"])
                opt.step()
        params = {n: p.detach().cpu() for n, p in engine.named_parameters()}
        torch.save({"losses": losses, "params": params}, Path(out_dir) / f"rank{role.rank}.pt")
    finally:
        shutdown_distributed()


def _target(step: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1000 + step)
    return torch.cumsum(torch.randn(B, 12, 2, generator=g) + 1.0, dim=1)


def _loss():  # noqa: ANN202 - the engine's loss
    from fusion.losses import LossConfig
    from parallel_backbones.engine import ModelLoss

    return ModelLoss(LossConfig(aux_weight=0.5))


SHARED_LR = 0.05  # two SGD steps move every branch and the fusion by well over the bounds below


def _one_process(autocast: str) -> tuple[list[float], dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """What ``_shared_worker`` trains, in one process: (losses, parameters after, parameters before)."""
    from parallel_backbones.engine import LocalEngine

    torch.manual_seed(0)
    model = ParallelNet(_cfg(fusion_decoder="select")).to(DEVICE)
    init = {n: p.detach().cpu().clone() for n, p in model.named_parameters()}
    gpu = GpuConfig(autocast=autocast)
    engine = LocalEngine(model, _loss(), DEVICE, lambda: autocast_context(gpu, DEVICE))
    opt = torch.optim.SGD(model.parameters(), lr=SHARED_LR)
    losses = []
    for step in range(2):
        images, state = _data(step)
        opt.zero_grad()
        losses.append(engine.train_step(images, state, _target(step))["loss"])
        opt.step()
    return losses, {n: p.detach().cpu() for n, p in model.named_parameters()}, init


@pytest.mark.timeout(150)
@pytest.mark.parametrize(("ranks", "autocast"), [(2, "off"), (4, "off"), (2, "bf16")])
def test_ranks_sharing_one_gpu_train_what_one_process_trains(
    tmp_path: Path, ranks: int, autocast: str
) -> None:
    from parallel_backbones.distributed import launch
    from tests.message_contract import contract_problems, message_count

    launch(_shared_worker, ranks, (str(tmp_path), autocast), join_timeout_s=120)
    got = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(ranks)]
    ref_losses, ref_params, init = _one_process(autocast)
    # the second loss is after a step: a run that did not train is far off. bf16: 1.6e-3 from one bf16
    # process measured on the CPU dry run, 1.5e-2 from a float32 one
    tol = 1e-4 if autocast == "off" else 1e-2
    assert got[0]["losses"] == pytest.approx(ref_losses, rel=tol)
    assert abs(ref_losses[1] - ref_losses[0]) > 5 * tol * abs(ref_losses[0]), ref_losses
    params = {n: v for g in got for n, v in g["params"].items()}
    assert sorted(params) == sorted(ref_params)
    # what the two steps changed, each branch and the fusion, relative to the change. float32: 1e-3 (a
    # group that did not move gives 1.0, a halved gradient 0.5). bf16 gradients of this random-init model
    # are mostly rounding noise: the runner against one bf16 process measured 0.14-0.78 a group on the CPU
    # dry run, a float32 process 1.16-1.28 (0.51 for the fusion), a group that did not move 1.0 exactly
    errors = _group_update_errors(params, ref_params, init)
    assert len(errors) == len(LAYERS) + 1
    assert all(e < (1e-3 if autocast == "off" else 0.9) for e, _ in errors.values()), errors
    assert all(size > 1e-3 for _, size in errors.values()), errors  # every group moved well past 1e-5
    assert message_count(tmp_path / "messages") > 0 and contract_problems(tmp_path / "messages") == []


def _nccl_step_worker(out_dir: str) -> None:
    from parallel_backbones.distributed import init_distributed, shutdown_distributed
    from parallel_backbones.placement import Placement
    from parallel_backbones.runner import FanInEngine

    env = init_distributed(timeout_s=60.0, device=DEVICE.type)  # one rank: NCCL on CUDA
    try:
        _strict_fp32()
        placement = Placement.from_world(len(LAYERS), 1)
        role = placement.role_from_mesh(placement.build_mesh(DEVICE.type))
        torch.manual_seed(0)
        torch.set_num_threads(1)  # the CPU dry run: the thread count of the test process
        engine = FanInEngine(ParallelNet(_cfg(fusion_decoder="select")).to(env.device), placement, role,
                             _loss().fan_in, env.device)
        opt = torch.optim.SGD(engine.parameters(), lr=1e-2, momentum=0.9)  # linear in the gradients
        images, state = _data(0)
        loss = engine.train_step(images.cpu(), state.cpu(), _target(0))["loss"]
        engine.clip_grad_norm(0.05)
        opt.step()
        model_state, opt_state = engine.checkpoint_state(opt)
        torch.save({"loss": loss, "backend": env.backend, "model": model_state, "optimizer": opt_state},
                   Path(out_dir) / "step.pt")
    finally:
        shutdown_distributed()


@pytest.mark.timeout(120)
def test_one_rank_nccl_step_with_clipping_and_the_checkpoint_gather(tmp_path: Path) -> None:
    from parallel_backbones.checkpoint import optimizer_state_by_name
    from parallel_backbones.distributed import launch
    from parallel_backbones.engine import LocalEngine

    launch(_nccl_step_worker, 1, (str(tmp_path),), join_timeout_s=100)
    got = torch.load(tmp_path / "step.pt", weights_only=True)
    assert got["backend"] == ("nccl" if DEVICE.type == "cuda" else "gloo")
    torch.manual_seed(0)
    model = ParallelNet(_cfg(fusion_decoder="select")).to(DEVICE)
    init = {n: p.detach().cpu().clone() for n, p in model.named_parameters()}
    engine = LocalEngine(model, _loss(), DEVICE)
    opt = torch.optim.SGD(model.parameters(), lr=1e-2, momentum=0.9)
    images, state = _data(0)
    loss = engine.train_step(images, state, _target(0))["loss"]
    norm = float(torch.cat([p.grad.flatten() for p in model.parameters()]).norm())
    assert norm > 0.05, norm  # the clipping below acts
    engine.clip_grad_norm(0.05)
    opt.step()
    assert got["loss"] == pytest.approx(loss, rel=1e-5)
    assert list(got["model"]) == list(model.state_dict())  # the single-process layout, in its order
    params = {n: p.detach().cpu() for n, p in model.named_parameters()}
    # the step's update of each branch and of the fusion (what a run that never trained gets wrong by 1.0)
    errors = _group_update_errors({n: got["model"][n] for n in params}, params, init)
    assert len(errors) == len(LAYERS) + 1 and all(e < 1e-3 for e, _ in errors.values()), errors
    for name, value in model.state_dict().items():  # and the buffers (BatchNorm's statistics)
        if name not in params:
            torch.testing.assert_close(got["model"][name], value.cpu(), rtol=1e-4, atol=1e-5, msg=name)
    # the optimizer's state by value: each parameter's momentum buffer (the clipped gradient)
    ref = optimizer_state_by_name(opt, model.named_parameters())
    assert sorted(got["optimizer"]["state"]) == sorted(ref["state"]) == sorted(params)
    zero = {n: torch.zeros_like(v) for n, v in params.items()}
    buffers = [{n: s["state"][n]["momentum_buffer"].cpu() for n in params} for s in (got["optimizer"], ref)]
    errors = _group_update_errors(buffers[0], buffers[1], zero)
    assert all(e < 1e-3 for e, _ in errors.values()), errors
    assert got["optimizer"]["param_groups"] == ref["param_groups"]


@pytest.mark.timeout(200)
def test_a_checkpoint_saved_with_more_visible_devices_resumes_here(tmp_path: Path) -> None:
    """A ``last.pt`` as a run with 4 visible GPUs wrote it before this version (one CUDA RNG state a
    device) resumes on this machine's one device, through the trainer."""
    import json

    from launch.config import load_config
    from launch.training.trainer import train
    from parallel_backbones.checkpoint import atomic_torch_save, read_checkpoint

    sets = [f"raster.image_size={S}", "model.width_mult=0.5", "model.hidden=64", "model.fusion_dim=32",
            "model.fusion_heads=2", "model.num_modes=6", "model.num_branch_modes=4", "train.batch_size=8",
            "train.epochs=2", "train.log_every=1", "train.progress=false", f"train.device={DEVICE.type}"]
    out = tmp_path / "run"
    train(load_config("quick", [*sets, "train.max_steps=2"]), out, _Scenes(16, 0), _Scenes(8, 1))
    ckpt = read_checkpoint(out / "last.pt")
    state = ckpt["rng"].get("cuda", torch.zeros(16, dtype=torch.uint8))
    ckpt["rng"]["cuda"] = [state.clone() for _ in range(4)]  # what get_rng_state_all() saved there
    atomic_torch_save(ckpt, out / "last.pt")
    train(load_config("quick", [*sets, "train.max_steps=4"]), out, _Scenes(16, 0), _Scenes(8, 1), resume=True)
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()
             if json.loads(x)["kind"] == "train"]
    assert steps == [1, 2, 3, 4]
