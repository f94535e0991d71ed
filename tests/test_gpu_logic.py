"""The CUDA-path logic that a CPU can check: device mapping under the common launchers (patched
``torch.cuda`` queries), CUDA RNG states across device counts, float32 losses under bf16 autocast, the
autocast and compile wiring of the branch-parallel runner (real gloo ranks, the real ParallelNet at tiny
settings, every message checked by ``tests/message_contract.py``; the ranks are the shared 2-rank job of
``tests/rank_jobs.py``), DDP replicas keeping their own
BatchNorm statistics, and ``batched`` refusing autocast."""

from __future__ import annotations

import contextlib
from pathlib import Path

import pytest
import torch
from torch import nn

from fusion.losses import LossConfig
from parallel_backbones import checkpoint as ckpt
from parallel_backbones import distributed as D
from parallel_backbones.config import ModelConfig
from parallel_backbones.engine import LocalEngine, ModelLoss, ModelOutput
from parallel_backbones.executors import ExecutorError, run_branches
from parallel_backbones.model import ParallelNet
from parallel_backbones.placement import Placement
from parallel_backbones.runner import FanInEngine
from tests.fanin_reference import groups
from tests.message_contract import contract_problems, message_count, recording

TINY = ModelConfig(branch_layers=["drivable+lane", "agents"], num_modes=3, num_branch_modes=2, image_size=32,
                   width_mult=0.25, hidden=16, fusion_dim=16, fusion_heads=2, fusion_layers=1,
                   fusion_decoder="select", head_init="scaled")
LOSS = LossConfig(aux_weight=0.5)


# ----------------------------------------------------------------------------- devices (patched torch.cuda)
@pytest.fixture
def fake_gpus(monkeypatch: pytest.MonkeyPatch):
    """``torch.cuda`` seen as ``n`` visible GPUs; returns a setter and the list of ``set_device`` calls."""
    chosen: list[int] = []

    def gpus(n: int, local_rank: int, local_world: int) -> list[int]:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: n > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: n)
        monkeypatch.setattr(torch.cuda, "set_device", lambda i: chosen.append(int(i)))
        monkeypatch.setenv("LOCAL_RANK", str(local_rank))
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(local_world))
        chosen.clear()
        return chosen

    return gpus


def test_device_mapping_follows_what_each_launcher_shows(fake_gpus) -> None:
    fake_gpus(4, 2, 4)  # torchrun on a 4-GPU node: every GPU visible, a GPU a local rank
    assert D.choose_backend(None) == ("nccl", torch.device("cuda", 2), 2)
    chosen = fake_gpus(1, 3, 4)  # SLURM --gpus-per-task=1 / a pod: each process sees only its own GPU
    assert D.choose_backend(None) == ("nccl", torch.device("cuda", 0), 3) and chosen == [0]
    for launcher in ("TORCHELASTIC_RUN_ID", D.SPAWNED_ENV):  # ... but ranks that torchrun or --nproc
        with pytest.MonkeyPatch.context() as mp:  # started see the same GPU: NCCL would refuse the pair
            mp.setenv(launcher, "1")
            with pytest.raises(RuntimeError, match="4 ranks on this node share 1 GPUs"):
                D.choose_backend(None)
    fake_gpus(2, 3, 4)  # 4 NCCL ranks on 2 visible GPUs: two would share one, which NCCL refuses
    with pytest.raises(RuntimeError, match="NCCL needs one GPU a rank.*dist.backend=gloo"):
        D.choose_backend("cuda")
    fake_gpus(1, 3, 4)  # ranks sharing one GPU on purpose: gloo with CUDA tensors staged through the CPU
    assert D.choose_backend("cuda", "gloo") == ("gloo", torch.device("cuda", 0), 3)
    fake_gpus(2, 1, 2)
    with pytest.raises(RuntimeError, match="share cuda:1"):  # both NCCL ranks on the one named device
        D.choose_backend("cuda:1")
    assert D.choose_backend("cuda:1", "gloo")[1] == torch.device("cuda", 1)
    assert D.choose_backend(None, "gloo") == ("gloo", torch.device("cpu"), 1)  # gloo + auto: the CPU
    with pytest.raises(RuntimeError, match="only 2 CUDA device"):
        D.choose_backend("cuda:5", "gloo")
    fake_gpus(0, 0, 1)
    assert D.choose_backend(None) == ("gloo", torch.device("cpu"), 0)
    with pytest.raises(RuntimeError, match="nccl needs CUDA"):
        D.choose_backend("cpu", "nccl")
    with pytest.raises(RuntimeError, match="no CUDA device is visible"):
        D.choose_backend("cuda")


def test_cuda_rng_state_is_the_devices_own_and_older_checkpoints_load(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    restored: list[torch.Tensor] = []
    mine = torch.arange(5, dtype=torch.uint8)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device="cuda": mine.clone())
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: pytest.fail("saved every device's state"))
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda s, device="cuda": restored.append(s))
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda s: pytest.fail("restored per device"))
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    state = ckpt.rng_state()
    assert torch.equal(state["cuda"], mine)
    ckpt.set_rng_state(state)
    # a checkpoint of an older version, written with 4 visible GPUs, resumed where 1 is visible
    four = [torch.full((5,), i, dtype=torch.uint8) for i in range(4)]
    ckpt.set_rng_state({**state, "cuda": four})
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 2)  # ... or as local rank 2 of 4
    ckpt.set_rng_state({**state, "cuda": four})
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 6)  # more devices now than then
    ckpt.set_rng_state({**state, "cuda": four})
    assert [int(s[0]) for s in restored[1:]] == [0, 2, 0] and torch.equal(restored[0], mine)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # resumed on a CPU: the CUDA state waits
    ckpt.set_rng_state({**state, "cuda": four})
    assert len(restored) == 4


# ----------------------------------------------------------------------------------- float32 losses
def test_loss_is_float32_under_autocast_and_the_target_is_not_rounded() -> None:
    torch.manual_seed(0)
    target = torch.cumsum(torch.full((4, 12, 2), 1.337), dim=1)  # end points ~ 16 m: bf16 steps of 0.125 m
    traj = (target[:, None] + 0.3 * torch.randn(4, 6, 12, 2)).to(torch.bfloat16)
    logits = torch.randn(4, 6).to(torch.bfloat16)
    loss_fn = ModelLoss(LossConfig())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss, terms = loss_fn(ModelOutput(traj, logits), target)
    ref, _ = ModelLoss(LossConfig())(ModelOutput(traj.float(), logits.float()), target)
    assert loss.dtype == torch.float32 and all(v.dtype == torch.float32 for v in terms.values())
    assert float(loss) == float(ref)  # the bf16 outputs widened, the float32 target as it is
    rounded, _ = ModelLoss(LossConfig())(ModelOutput(traj.float(), logits.float()),
                                         target.to(torch.bfloat16).float())
    assert float(rounded) != float(ref)  # what casting the target to the outputs' dtype used to give


# ------------------------------------------------------------------- the runner under autocast (gloo)
def _batch(step: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(100 + step)
    images = torch.randint(0, 256, (6, 2, 3, 32, 32), dtype=torch.uint8, generator=g)
    state = torch.randn(6, 3, generator=g)
    target = torch.cumsum(torch.randn(6, 12, 2, generator=g) + 1.0, dim=1)
    return images, state, target


def _bf16() -> contextlib.AbstractContextManager:
    return torch.autocast("cpu", dtype=torch.bfloat16)


def _dtypes_seen(log: list[str]):
    """A fan-in loss that records the dtype of the fused output it gets and of what ``total_loss`` gets
    (``engine_module.total_loss`` wrapped; the caller restores it)."""
    import parallel_backbones.engine as engine_module

    inner = engine_module.total_loss

    def total(fused, hyps, target, cfg):  # noqa: ANN001, ANN202 - the signature of total_loss
        log.append(f"total_loss {fused[0].dtype} {target.dtype} {hyps[0].trajectories.dtype}")
        return inner(fused, hyps, target, cfg)

    engine_module.total_loss = total
    loss = ModelLoss(LOSS)

    return loss.fan_in


STEPS = 2


def autocast_task(folder: Path) -> None:
    """One rank of the shared 2-rank job (``tests/rank_jobs.py``): two bf16 training steps of the fan-in
    and a third whose gradients are kept, the dtypes the stages and the loss saw, every message recorded."""
    import parallel_backbones.engine as engine_module

    rank = torch.distributed.get_rank()
    torch.manual_seed(0)
    model = ParallelNet(TINY)
    placement = Placement.from_world(2, torch.distributed.get_world_size())
    role = placement.role_from_mesh(placement.build_mesh("cpu"))
    seen: list[str] = []
    for name, layer in (("fusion", model.fusion.score_head), ("branch", model.branches[role.rank].fc2)):
        layer.register_forward_hook(lambda m, i, o, name=name: seen.append(f"{name} {o.dtype}"))
    real_total_loss = engine_module.total_loss
    try:
        engine = FanInEngine(model, placement, role, _dtypes_seen(seen), torch.device("cpu"), autocast=_bf16)
        losses = []
        with recording(folder / "messages"):
            for step in range(STEPS):
                images, state, target = _batch(step)
                engine.train(True)
                losses.append(engine.train_step(images, state, target)["loss"])
                for p in engine.parameters():
                    p.grad = None
        images, state, target = _batch(STEPS)  # one more step, its gradients kept for the comparison
        engine.train_step(images, state, target)
    finally:
        engine_module.total_loss = real_total_loss
    torch.save({"losses": losses, "seen": seen,
                "grads": {n: p.grad.detach().clone() for n, p in engine.named_parameters()}},
               folder / f"rank{rank}.pt")


def _dp_cfg() -> ModelConfig:
    return ModelConfig(**{**TINY.__dict__, "branch_layers": ["agents"], "num_branch_modes": 3})


def ddp_statistics_task(folder: Path) -> None:
    """One rank of the shared 2-rank job: one branch replicated over dp = 2, two training steps; its first
    BatchNorm's running mean and its rows."""
    torch.manual_seed(0)
    placement = Placement.from_world(1, torch.distributed.get_world_size())  # one branch, dp = 2
    mesh = placement.build_mesh("cpu")
    role = placement.role_from_mesh(mesh)
    engine = FanInEngine(ParallelNet(_dp_cfg()), placement, role, ModelLoss(LOSS).fan_in, torch.device("cpu"),
                         dp_group=mesh["dp"].get_group())
    for step in range(2):
        images, state, target = _batch(step)
        shard = [engine.column_shard(t) for t in (images[:, :1], state, target)]
        engine.train_step(*shard, global_batch=6)
    bn = engine.model.branches[0].backbone.features[0][1]
    torch.save({"mean": bn.running_mean.clone(), "rows": engine.shard(range(6))},
               folder / f"rank{role.rank}.pt")


RANK_TASKS = {2: ("autocast_task", "ddp_statistics_task")}


def _one_process(autocast: bool) -> tuple[list[float], dict[str, torch.Tensor]]:
    """What ``autocast_task`` does, in one process (``LocalEngine``, bf16 or float32): the losses of its
    ``STEPS`` steps and the gradients of the next."""
    torch.manual_seed(0)
    model = ParallelNet(TINY)
    local = LocalEngine(model, ModelLoss(LOSS), torch.device("cpu"),
                        _bf16 if autocast else contextlib.nullcontext)
    losses = []
    for step in range(STEPS):
        losses.append(local.train_step(*_batch(step))["loss"])
        model.zero_grad(set_to_none=True)
    local.train_step(*_batch(STEPS))
    return losses, {n: p.grad.detach().clone() for n, p in model.named_parameters()}


def _group_errors(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> dict[str, float]:
    """|got - want| / |want| of each parameter group's gradient (every branch, the fusion)."""
    out = {}
    for group, names in groups(list(want)).items():
        a, b = (torch.cat([x[n].flatten() for n in names]) for x in (got, want))
        out[group] = float((a - b).norm() / b.norm())
    return out


LOSS_RTOL = 5e-4  # bf16 runner vs bf16 process: 1.1e-4 measured; vs a float32 process 1.3e-3
GRAD_RTOL = 0.05  # each group: 1.5e-2 - 2.0e-2 measured; a float32 group's gradient is 0.5 - 1.9 away


def test_runner_trains_under_autocast_like_one_process_with_float32_losses(rank_job) -> None:  # noqa: ANN001
    """The bf16 runner (2 ranks) against one bf16 process: every loss to ``LOSS_RTOL`` and the gradient of
    each branch and of the fusion to ``GRAD_RTOL``, bounds a float32 process fails (so a rank outside
    autocast fails them); the fusion and every branch ran in bf16, the loss in float32 on a float32 target
    at every step; every message kept the contract."""
    folder = rank_job(2, "tests.test_gpu_logic:autocast_task")
    ranks = [torch.load(folder / f"rank{r}.pt", weights_only=True) for r in range(2)]
    ref_losses, ref_grads = _one_process(autocast=True)
    fp32_losses, fp32_grads = _one_process(autocast=False)
    assert ranks[0]["losses"] == ranks[1]["losses"]  # every rank reports the global loss
    assert len(ranks[0]["losses"]) == STEPS
    for got, want, fp32 in zip(ranks[0]["losses"], ref_losses, fp32_losses, strict=True):
        assert abs(got - want) < LOSS_RTOL * abs(want) < abs(fp32 - want), (got, want, fp32)
    # (no per-parameter bound: a BatchNorm bias before another BatchNorm has a gradient that is zero up to
    # rounding, so only each group's gradient as one vector has a relative bound in bf16)
    grads = {**ranks[0]["grads"], **ranks[1]["grads"]}
    assert sorted(grads) == sorted(ref_grads)
    errors, fp32_errors = _group_errors(grads, ref_grads), _group_errors(fp32_grads, ref_grads)
    assert set(errors) == {"branches.0", "branches.1", "fusion"}
    assert all(e < GRAD_RTOL for e in errors.values()), errors
    assert all(e > 4 * GRAD_RTOL for e in fp32_errors.values()), fp32_errors  # the bound can tell them apart
    # the fusion (rank 0) and each rank's branch ran in bf16, at every step (3 a rank) ...
    seen = [ranks[r]["seen"] for r in range(2)]
    assert seen[0].count("fusion torch.bfloat16") == STEPS + 1 and "fusion torch.float32" not in seen[0]
    for r in range(2):  # (each rank's first branch forward is the layout probe: no grad, float32)
        probe = ["branch torch.float32"]
        bf16 = ["branch torch.bfloat16"] * (STEPS + 1)
        assert [x for x in seen[r] if x.startswith("branch")] == probe + bf16, seen[r]
    # ... and the loss in float32 on a float32 target, at every step
    losses = [s for s in seen[0] if s.startswith("total_loss")]
    assert losses == ["total_loss torch.float32 torch.float32 torch.float32"] * (STEPS + 1), seen[0]
    assert message_count(folder / "messages") > 0
    assert contract_problems(folder / "messages") == []


def test_runner_compiles_its_stages_when_asked(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    compiled: list[tuple[str, str | None]] = []
    monkeypatch.setattr(nn.Module, "compile", lambda self, **kw: compiled.append((type(self).__name__,
                                                                                  kw.get("mode"))))
    store = tmp_path / "store"
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{store}", rank=0, world_size=1)
    try:
        placement = Placement.from_world(2, 1)
        role = placement.role_from_mesh(placement.build_mesh("cpu"))
        FanInEngine(ParallelNet(TINY), placement, role, None, torch.device("cpu"),
                    compile_mode="max-autotune")
        FanInEngine(ParallelNet(TINY), placement, role, None, torch.device("cpu"))
    finally:
        dist.destroy_process_group()
    assert compiled == [("_BranchStage", "max-autotune"), ("_FusionStage", "max-autotune")]


# ------------------------------------------------------------- DDP replicas keep their own statistics
def test_ddp_replicas_keep_their_own_batchnorm_statistics(rank_job) -> None:  # noqa: ANN001
    folder = rank_job(2, "tests.test_gpu_logic:ddp_statistics_task")
    got = [torch.load(folder / f"rank{r}.pt", weights_only=True) for r in range(2)]
    assert not torch.equal(got[0]["mean"], got[1]["mean"])  # each replica saw its own shard
    # replica 1's statistics are those of a branch that saw only replica 1's rows (no broadcast from 0)
    torch.manual_seed(0)
    branch = ParallelNet(_dp_cfg()).branches[0].train()
    bn = branch.backbone.features[0][1]
    for step in range(2):
        images, state, _ = _batch(step)
        rows = got[1]["rows"]
        with torch.no_grad():
            branch(images[rows, 0], state[rows])
    assert torch.allclose(got[1]["mean"], bn.running_mean, atol=1e-6)


def test_batched_executor_refuses_autocast() -> None:
    model = ParallelNet(TINY)
    images, state, _ = _batch(0)
    with _bf16(), pytest.raises(ExecutorError, match="pytorch#192617"):
        run_branches(model.branches, images, state, "batched")
