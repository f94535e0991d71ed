"""The branch-parallel fan-in step against a single process, with real gloo processes.

- the fan-in engine in every layout of the README's table (W = 1, 2, 3, 4, hybrid 2 x 2, dedicated fusion,
  micro-batches, hybrid with micro-batches), staged messages (ranks sharing a GPU; the CUDA-only calls done
  on the CPU) and inference, on stand-in branches (``TinyBranch`` / ``TinyFusion``: a convolution with
  BatchNorm and linear heads, the model's interface ``branch(images [B,3,H,W], state [B,3]) ->
  NamedTuple(trajectories [B,K_b,12,2], logits [B,K_b], feature [B,D])``, ``model.fuse(list)``): 3 Adam
  steps against one process that cuts the batch the same way, parameters and each group's last gradient
  (Adam's update hides a scaled gradient); the ranks of each world size are one shared job
  (``tests/rank_jobs.py``);
- the real ParallelNet (the tiny preset) through the trainer on the mini world's raster cache: a rank
  SIGKILLed mid-run and the restart, one process resumed on a dedicated fusion layout (clipped, compiled),
  2 branch rows x dp 2 rasterizing on the fly, each against a plain loop over the model and its loss
  (``tests/fanin_reference.py``, no engine) by every branch's and the fusion's update and every loss, the
  ranks' messages, compile calls and datasets recorded (``tests/rank_records.py``).
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import Dataset

from data.atomic import read_jsonl
from data.dataset import epoch_batches
from launch.config import RunConfig, load_config
from launch.training.build import load_run_model, run_datasets
from launch.training.trainer import train
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.distributed import DistributedRunError, init_distributed, launch
from parallel_backbones.model import ParallelNet
from parallel_backbones.placement import Placement, PlacementError
from parallel_backbones.runner import FanInEngine
from tests.fanin_reference import Reference, assert_losses_match, assert_updates_match, groups, plain_loop
from tests.message_contract import contract_problems, message_count, recording
from tests.rank_records import Recorded, built, compiled
from tests.settings import MINI_VERSION, PG_TIMEOUT_S, TINY_TRAINING, run_command

N_BRANCHES = 4
K_B, K, D = 2, 3, 8
H = W = 12
STEPS = 3
BATCH = 8


# ============================================================ the fan-in engine, on stand-in branches
class Out(NamedTuple):
    trajectories: Tensor
    logits: Tensor
    feature: Tensor


class TinyBranch(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, 4, 3, padding=1, bias=False),
            nn.BatchNorm2d(4),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Linear(4 + 3, K_B * 24 + K_B + D)

    def forward(self, images: Tensor, state: Tensor) -> Out:
        z = self.head(torch.cat([self.conv(images.float() / 255.0), state], 1))
        b = z.shape[0]
        return Out(
            z[:, : K_B * 24].reshape(b, K_B, 12, 2), z[:, K_B * 24 : K_B * 25], torch.tanh(z[:, K_B * 25 :])
        )


class TinyFusion(nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.mix = nn.Linear(n * (D + K_B), K * 25)

    def forward(self, hyps: list[Out]) -> tuple[Tensor, Tensor]:
        z = self.mix(torch.cat([torch.cat([h.feature, h.logits], 1) for h in hyps], 1))
        base = torch.stack([h.trajectories.mean(1) for h in hyps], 1).mean(1, keepdim=True)
        return base + z[:, : K * 24].reshape(-1, K, 12, 2), z[:, K * 24 :]


class TinyNet(nn.Module):
    def __init__(self, n: int = N_BRANCHES) -> None:
        super().__init__()
        self.branches = nn.ModuleList(TinyBranch() for _ in range(n))
        self.fusion = TinyFusion(n)

    def fuse(self, hyps: list[Out]) -> tuple[Tensor, Tensor]:
        return self.fusion(hyps)


def tiny_loss(
    fused: tuple[Tensor, Tensor], hyps: list[Out], target: Tensor
) -> tuple[Tensor, dict[str, Tensor]]:
    traj, logits = fused
    err = (traj - target[:, None]).norm(dim=-1).mean(-1)  # [B, K]
    best = err.argmin(1)
    reg = err.gather(1, best[:, None]).mean()
    cls = nn.functional.cross_entropy(logits, best)
    branch = sum((h.trajectories - target[:, None]).pow(2).mean() for h in hyps) / len(hyps)
    return reg + cls + 0.1 * branch, {"reg": reg.detach(), "cls": cls.detach()}


def make_data(step: int, batch: int = BATCH, n: int = N_BRANCHES) -> tuple[Tensor, Tensor, Tensor]:
    g = torch.Generator().manual_seed(1000 + step)
    images = torch.randint(0, 256, (batch, n, 3, H, W), generator=g, dtype=torch.uint8)
    return images, torch.randn(batch, 3, generator=g), torch.randn(batch, 12, 2, generator=g)


def make_model(n: int = N_BRANCHES) -> TinyNet:
    torch.manual_seed(0)
    return TinyNet(n)


def reference_params(n: int, chunks: int, steps: int = STEPS) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """Single process; the global batch cut into ``chunks`` pieces the way dp x m cuts it. -> (parameters
    after ``steps`` Adam steps, the gradients of the last step)."""
    torch.set_num_threads(1)
    model = make_model(n)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    grads: dict[str, Tensor] = {}
    for step in range(steps):
        images, state, target = make_data(step, n=n)
        opt.zero_grad()
        for img, st, tgt in zip(
            *(torch.tensor_split(t, chunks) for t in (images, state, target)), strict=True
        ):
            hyps = [br(img[:, j], st) for j, br in enumerate(model.branches)]
            loss, _ = tiny_loss(model.fuse(hyps), hyps, tgt)
            (loss * img.shape[0] / BATCH).backward()
        grads = {k: v.grad.detach().clone() for k, v in model.named_parameters()}
        opt.step()
    return {k: v.detach().clone() for k, v in model.named_parameters()}, grads


def assert_gradients_match(got: dict[str, Tensor], want: dict[str, Tensor], label: str) -> None:
    """Each parameter group's gradient (every branch, the fusion) within 1e-4 of its norm: Adam's update
    hides a scaled gradient, the gradient does not."""
    for group, names in groups(list(want)).items():
        a, b = (torch.cat([x[k].flatten() for k in names]) for x in (got, want))
        assert float((a - b).norm() / b.norm()) < 1e-4, f"{label}: the gradient of {group}"


# (name, world size, branches, dp, dedicated fusion, micro-batches)
LAYOUTS = [
    ("W=1", 1, 4, None, False, 1),  # one rank: every branch and the fusion
    ("W=2", 2, 4, None, False, 1),  # two branches a rank
    ("W=2 m=2", 2, 4, None, False, 2),  # GPipe micro-batches
    ("W=3", 3, 4, None, False, 1),  # uneven: 1 + 1 + 2 (lightest on the fusion rank)
    ("W=3 dedicated fusion", 3, 2, None, True, 1),
    ("W=4", 4, 4, None, False, 1),  # one branch a rank
    ("W=4 hybrid 2x2", 4, 2, None, False, 1),  # 2 branches x 2 dp (DDP inside each dp group)
    ("W=4 hybrid 2x2 m=2", 4, 2, 2, False, 2),  # hybrid with micro-batches
]


def layouts_task(folder: Path) -> None:
    """Every layout of ``LAYOUTS`` with this job's world size: 3 Adam steps, each rank's parameters saved,
    every point-to-point message recorded for NCCL's contract."""
    world = dist.get_world_size()
    for name, w, n, dp, dedicated, m in LAYOUTS:
        if w != world:
            continue
        out = folder / name
        out.mkdir(parents=True, exist_ok=True)
        placement = Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
        mesh = placement.build_mesh("cpu")
        role = placement.role_from_mesh(mesh)
        engine = FanInEngine(make_model(n), placement, role, tiny_loss, torch.device("cpu"), micro_batches=m,
                             dp_group=mesh["dp"].get_group() if placement.dp > 1 else None)
        _train_stand_ins(engine, n, out)
        dist.barrier()


def _train_stand_ins(engine: FanInEngine, n: int, out: Path) -> None:
    """3 Adam steps, every message recorded; this rank's parameters and last gradients saved."""
    opt = torch.optim.Adam(engine.parameters(), lr=1e-2)
    with recording(out / "messages"):  # every message checked against NCCL's contract
        for step in range(STEPS):
            images, state, target = make_data(step, n=n)
            opt.zero_grad()
            engine.train_step(engine.column_shard(images), engine.column_shard(state),
                              engine.column_shard(target), global_batch=BATCH)
            grads = {name: p.grad.detach().clone() for name, p in engine.named_parameters()}
            opt.step()
    torch.save({"params": {name: p.detach() for name, p in engine.named_parameters()}, "grads": grads},
               out / f"rank{dist.get_rank()}.pt")


def inference_task(folder: Path) -> None:
    """Inference with 4 stand-in branches on 3 ranks (1 + 1 + 2): the fusion rank's output."""
    placement = Placement.from_world(4, dist.get_world_size())
    role = placement.role_from_mesh(placement.build_mesh("cpu"))
    engine = FanInEngine(make_model(4), placement, role, None, torch.device("cpu")).eval()
    images, state, _ = make_data(0)
    with recording(folder / "messages"):
        out = engine.infer(images, state)
    assert (out is None) == (not role.is_fusion)
    if out is not None:
        torch.save({"traj": out[0], "logits": out[1]}, folder / "infer.pt")


class _CountedP2P:
    """``torch.distributed`` with ``isend`` / ``irecv`` replaced; every other name is the real one."""

    def __init__(self, isend: object, irecv: object) -> None:
        self.isend, self.irecv = isend, irecv

    def __getattr__(self, name: str) -> object:
        return getattr(dist, name)


class _HostStaging:
    """``torch`` as ``parallel_backbones.wire`` sees it, with staging's CUDA-only calls done on the CPU:
    ``torch.empty(..., pin_memory=True)`` allocates (and counts) an ordinary host buffer, and
    ``torch.cuda.current_stream(device).synchronize()`` is counted. ``dist`` wraps the point-to-point
    calls to count those whose tensor is one of the staging buffers."""

    def __init__(self) -> None:
        self.counts = {"pinned": 0, "synchronize": 0, "through_host": 0, "messages": 0}
        self.buffers: set[int] = set()
        self.cuda = type("cuda", (), {"current_stream": staticmethod(self._stream)})
        self.dist = _CountedP2P(self._p2p("isend"), self._p2p("irecv"))

    def __getattr__(self, name: str) -> object:
        return getattr(torch, name)

    def empty(self, *shape: object, pin_memory: bool = False, **kw: object) -> Tensor:
        t = torch.empty(*shape, **kw)
        if pin_memory:
            self.counts["pinned"] += 1
            self.buffers.add(t.data_ptr())
        return t

    def _stream(self, device: torch.device) -> object:
        counts = self.counts
        return type("stream", (), {"synchronize": staticmethod(
            lambda: counts.__setitem__("synchronize", counts["synchronize"] + 1))})

    def _p2p(self, name: str) -> object:
        def call(tensor: Tensor, *args: object, **kw: object) -> object:
            self.counts["messages"] += 1
            self.counts["through_host"] += tensor.data_ptr() in self.buffers
            return getattr(dist, name)(tensor, *args, **kw)  # looked up now: the recording's wrapper
        return call


def staged_task(folder: Path) -> None:
    """W = 2 with 2 micro-batches, messages staged as for ranks sharing a GPU (``Link(staged=True)``), its
    CUDA-only calls done on the CPU (``_HostStaging``, patched into ``parallel_backbones.wire``)."""
    import parallel_backbones.wire as wire

    placement = Placement.from_world(4, 2)
    role = placement.role_from_mesh(placement.build_mesh("cpu"))
    engine = FanInEngine(make_model(4), placement, role, tiny_loss, torch.device("cpu"), micro_batches=2)
    engine.core.link = wire.Link(torch.device("cpu"))  # a CPU link, then staged as on a CUDA device
    engine.core.link.staged = True
    staging = _HostStaging()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(wire, "torch", staging)
        mp.setattr(wire, "dist", staging.dist)
        _train_stand_ins(engine, 4, folder)
    (folder / f"staging{dist.get_rank()}.json").write_text(json.dumps(staging.counts))


RANK_TASKS = {1: ("layouts_task",), 2: ("layouts_task", "staged_task"), 3: ("layouts_task", "inference_task"),
              4: ("layouts_task",)}


def test_staged_messages_train_what_one_process_trains(rank_job) -> None:  # noqa: ANN001
    """The several-ranks-on-one-GPU path on real gloo ranks: every message goes through a staging buffer
    (each receive into one, each send from one after a stream synchronisation), and training equals one
    process (parameters, last gradients, the message contract)."""
    folder = rank_job(2, "tests.test_runner:staged_task")
    _assert_like_one_process(folder, 2, 4, 2, "W=2 m=2 staged")
    for r in range(2):
        counts = json.loads((folder / f"staging{r}.json").read_text())
        log = json.loads((folder / "messages" / f"rank{r}.json").read_text())
        sends = sum(m["op"] == "send" for m in log)
        assert counts["through_host"] == counts["messages"] == counts["pinned"] == len(log) > 0, counts
        assert counts["synchronize"] == sends > 0, (r, counts)


def test_the_contract_check_flags_each_kind_of_breach(tmp_path: Path) -> None:
    """``contract_problems`` itself: silent on a good log; a non-contiguous message, a missing receive,
    a dtype or a shape that differs, a receive from a rank that sends nothing, each flagged."""
    def msg(op: str, peer: int, shape: tuple[int, ...] = (2, 3), dtype: str = "torch.float32",
            contiguous: bool = True) -> dict:
        return {"op": op, "peer": peer, "dtype": dtype, "shape": list(shape), "contiguous": contiguous,
                "device": "cpu"}

    def problems(rank0: list[dict], rank1: list[dict]) -> list[str]:
        folder = tmp_path / str(len(list(tmp_path.iterdir())))
        folder.mkdir()
        (folder / "rank0.json").write_text(json.dumps(rank0))
        (folder / "rank1.jsonl").write_text("".join(json.dumps(m) + "\n" for m in rank1))
        return contract_problems(folder)

    good = [msg("send", 1), msg("recv", 1, (4,))], [msg("recv", 0), msg("send", 0, (4,))]
    assert problems(*good) == [] and message_count(tmp_path / "0") == 4
    assert "not contiguous" in " ".join(problems([msg("send", 1, contiguous=False)], [msg("recv", 0)]))
    assert "which posts 0 receives" in " ".join(problems([msg("send", 1)], []))
    assert "received into torch.bfloat16" in " ".join(problems([msg("send", 1)],
                                                                [msg("recv", 0, dtype="torch.bfloat16")]))
    assert "into torch.float32 [3, 2]" in " ".join(problems([msg("send", 1)], [msg("recv", 0, (3, 2))]))
    assert "which sends it nothing" in " ".join(problems([], [msg("recv", 0)]))


@pytest.mark.parametrize("layout", LAYOUTS, ids=[x[0] for x in LAYOUTS])
def test_parameters_and_gradients_match_single_process(rank_job, layout: tuple) -> None:  # noqa: ANN001
    name, world, n, dp, dedicated, m = layout
    folder = rank_job(world, "tests.test_runner:layouts_task") / name
    placement = Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
    _assert_like_one_process(folder, world, n, placement.dp * m, name)
    assert (message_count(folder / "messages") > 0) == (placement.mesh_rows > 1)


def _assert_like_one_process(folder: Path, world: int, n: int, chunks: int, label: str) -> None:
    """The ranks' parameters (to 1e-5) and last gradients (each group to 1e-4 of its norm) equal one
    process's; DDP replicas identical; every message kept NCCL's contract."""
    ref, ref_grads = reference_params(n, chunks=chunks)
    seen: dict[str, Tensor] = {}
    grads: dict[str, Tensor] = {}
    for r in range(world):
        saved = torch.load(folder / f"rank{r}.pt", weights_only=True)
        for key, value in saved["params"].items():
            if key in seen:  # a DDP replica: identical to the first copy
                torch.testing.assert_close(value, seen[key], rtol=0, atol=0, msg=f"replicas differ: {key}")
            seen[key] = value
        grads.update(saved["grads"])
    assert set(seen) == set(ref), "some parameters were placed on no rank"
    for key, value in ref.items():
        torch.testing.assert_close(seen[key], value, rtol=0, atol=1e-5, msg=f"parameter {key}")
    assert_gradients_match(grads, ref_grads, label)
    assert contract_problems(folder / "messages") == []
    # the steps really trained: every parameter moved away from its initialisation
    init = dict(make_model(n).named_parameters())
    assert all((ref[k] - init[k].detach()).abs().max() > 1e-3 for k in ref)


def test_micro_batched_differs_from_full_batch_with_batchnorm() -> None:
    """Guard for the test above: BatchNorm makes m=2 a different computation, so the reference must
    micro-batch the same way (otherwise the equality tests could not tell the two apart)."""
    a, b = reference_params(4, 1, steps=1)[0], reference_params(4, 2, steps=1)[0]
    assert max((a[k] - b[k]).abs().max().item() for k in a) > 1e-5


def test_inference_matches_single_process(rank_job) -> None:  # noqa: ANN001
    folder = rank_job(3, "tests.test_runner:inference_task")
    got = torch.load(folder / "infer.pt", weights_only=True)
    assert message_count(folder / "messages") > 0 and contract_problems(folder / "messages") == []
    model = make_model(4).eval()
    images, state, _ = make_data(0)
    with torch.no_grad():
        traj, logits = model.fuse([br(images[:, j], state) for j, br in enumerate(model.branches)])
    torch.testing.assert_close(got["traj"], traj, rtol=0, atol=1e-5)
    torch.testing.assert_close(got["logits"], logits, rtol=0, atol=1e-5)


# ------------------------------------------------------------------ ranks that fail, ranks that die
def _rank_raises(marker: str) -> None:
    """Rank 1 raises a one-line-plus-fix error; rank 0 waits for it in a collective."""
    from data.cache import CacheError

    init_distributed(timeout_s=PG_TIMEOUT_S, device="cpu")
    if dist.get_rank() == 1:
        raise CacheError("no raster cache at /x/mini_val;\ncreate it with `parallelnet ...`")
    dist.barrier()  # never passes: its peer is gone
    Path(marker).write_text("rank 0 went on")


@pytest.mark.timeout(120)
def test_a_rank_that_raises_fails_every_rank_with_its_own_exception(tmp_path: Path) -> None:
    """What ``train --nproc N`` and ``evaluate --nproc N`` print when a rank fails: the launcher's error is
    one line naming the rank that failed first, and its ``cause`` is that rank's own exception (type and
    message), so the command prints the line one process would; the traceback stays in ``details``; no
    rank goes on."""
    from data.cache import CacheError

    with pytest.raises(DistributedRunError) as info:
        launch(_rank_raises, 2, (str(tmp_path / "went-on"),), join_timeout_s=100)
    err = info.value
    assert "\n" not in str(err)
    assert str(err).startswith("rank 1 of 2 failed first: CacheError: no raster cache at /x/mini_val; create")
    assert isinstance(err.cause, CacheError) and "parallelnet ..." in str(err.cause)
    assert "Traceback" in err.details and "_rank_raises" in err.details
    assert not (tmp_path / "went-on").exists()


def _report_surroundings(out: str) -> None:
    """Write what a rank sees of its launcher: an environment variable, the working folder, the rank."""
    Path(out, f"rank{os.environ['RANK']}.json").write_text(json.dumps(
        {"var": os.environ.get("PARALLELNET_TEST_VAR"), "cwd": os.getcwd()}))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("start_method", ["forkserver", "spawn"])
def test_ranks_see_the_launchers_environment_and_folder_as_at_the_call(
    start_method: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A forkserver outlives the launch that started it and its children inherit the server's own
    environment: ``launch`` still hands each rank the launcher's ``os.environ`` and working folder as they
    are at the call (here changed after a first launch started the server)."""
    first = tmp_path / "first"
    first.mkdir()
    launch(_report_surroundings, 1, (str(first),), join_timeout_s=100, start_method=start_method)
    monkeypatch.setenv("PARALLELNET_TEST_VAR", "changed after the first launch")
    monkeypatch.chdir(tmp_path)
    nproc = 2 if start_method == "forkserver" else 1  # a spawned rank costs ~5 CPU-s of imports
    launch(_report_surroundings, nproc, (str(tmp_path),), join_timeout_s=100, start_method=start_method)
    for rank in range(nproc):
        seen = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert seen == {"var": "changed after the first launch", "cwd": str(tmp_path)}, rank


def _survivor_worker(out_dir: str) -> None:
    """Rank 1 dies abruptly after the first step; rank 0 is blocked on it and must leave by itself."""
    env = init_distributed(timeout_s=10.0, device="cpu")
    torch.set_num_threads(1)
    placement = Placement.from_world(4, env.world_size)
    role = placement.role_from_mesh(placement.build_mesh("cpu"))
    engine = FanInEngine(make_model(4), placement, role, tiny_loss, env.device)
    for step in range(3):
        if role.rank == 1 and step == 1:
            os.kill(os.getpid(), signal.SIGKILL)
        engine.train_step(*make_data(step))
    Path(out_dir, f"done{role.rank}").write_text("finished")


@pytest.mark.timeout(60)
def test_survivors_of_a_dead_peer_exit_nonzero_within_the_timeout(tmp_path: Path) -> None:
    """Without a launcher to terminate them, the other ranks still leave (error, no hang)."""
    import multiprocessing as mp

    from parallel_backbones.distributed import _spawned, free_port

    ctx = mp.get_context("spawn")
    port = str(free_port())
    procs = [
        ctx.Process(target=_spawned, args=(r, _survivor_worker, 2, "tcp", port, 2, (str(tmp_path),)))
        for r in range(2)
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=40)
    alive = [p.is_alive() for p in procs]
    for p in procs:
        if p.is_alive():
            p.kill()
    assert not any(alive), "a rank hung on its dead peer"
    assert procs[1].exitcode == -signal.SIGKILL
    assert procs[0].exitcode != 0
    assert not list(tmp_path.glob("done*"))


# ============================================= the real ParallelNet through the trainer, on the mini world
# SGD (an update linear in the gradients: a lost or halved gradient shows) at a rate where every branch and
# the fusion move by 0.1-3 % of their size in 4 steps; momentum, so a resume must restore the optimizer
SGD = ("optim.name=sgd", "optim.lr=0.05", "optim.momentum=0.9", "optim.grad_clip=0")
CLIPPED = ("optim.grad_clip=10",)  # below every step's gradient norm (checked): clipping acts at each step
EPOCHS = 2  # 2 steps an epoch: 4 steps


def run_config(world: Path, cache: Path | None, *extra: str, **placement: object) -> RunConfig:
    """The tiny preset on the mini world (from ``cache``, or rasterized on the fly without it), 2 epochs,
    SGD with momentum, ``extra`` and ``dist.*`` settings added."""
    sets = [f"data.dataroot={json.dumps(str(world))}", f"data.version={MINI_VERSION}", *TINY_TRAINING,
            f"train.epochs={EPOCHS}", f"dist.timeout_s={PG_TIMEOUT_S}", "model.fusion_readout=top",
            *SGD, *extra, *(f"dist.{k}={v}" for k, v in placement.items())]
    if cache is not None:
        sets.append(f"data.cache={json.dumps(str(cache))}")
    return load_config("tiny", sets)


class Runs(NamedTuple):
    world: Path
    cache: Path
    train_set: Dataset
    val_set: Dataset


@pytest.fixture(scope="module")
def runs(mini_world: Path, quick_cache: Path) -> Runs:
    """The cache's tiny datasets."""
    cfg = run_config(mini_world, quick_cache)
    train_set, val_set = run_datasets(cfg, None, None, cfg.model.branch_layers)
    return Runs(mini_world, quick_cache, train_set, val_set)


def _state(run: Path) -> dict[str, Tensor]:
    return read_checkpoint(run / "last.pt")["model"]


def _losses(run: Path) -> list[tuple[str, int, float]]:
    """(kind, step, training or validation loss) of each train and val record of a run's metrics.jsonl
    (``launch`` and ``stop`` records left out)."""
    records = [r for r in read_jsonl(run / "metrics.jsonl") if r["kind"] in ("train", "val")]
    return [(r["kind"], r["step"], r.get("loss", r.get("val_loss"))) for r in records]


def _assert_trains_like(run: Path, ref: Reference, label: str, buffers: bool = True,
                        val: bool = True) -> None:
    """``run`` changed every parameter group as the plain loop ``ref`` did, logged its losses (``val``:
    the validation losses too) and, with ``buffers``, ends with its BatchNorm statistics."""
    got = _state(run)
    assert_updates_match(got, ref, label)
    losses, want = _losses(run), ref
    if not val:
        losses, want = [x for x in losses if x[0] == "train"], ref._replace(
            losses=[x for x in ref.losses if x[0] == "train"])
    assert_losses_match(losses, want, label)
    if buffers:
        assert set(got) == set(ref.state), label
        for name in sorted(set(ref.state) - set(ref.init)):
            torch.testing.assert_close(got[name], ref.state[name], rtol=1e-4, atol=1e-5, msg=name)


def _assert_messages_kept_the_contract(folder: Path, ranks: int) -> None:
    logs = sorted(p.name for p in (folder / "messages").glob("rank*.jsonl"))
    assert logs == [f"rank{r}.jsonl" for r in range(ranks)], logs  # every rank exchanged messages
    assert contract_problems(folder / "messages") == []


def test_clipping_acts_at_every_step_of_the_clipped_comparison(runs: Runs) -> None:
    """Guard for the dedicated-fusion comparison below: under ``CLIPPED`` each of the 4 steps' gradient
    norm (before clipping) is above the limit, so the runner's clipping changes every step compared."""
    cfg = run_config(runs.world, runs.cache, *CLIPPED)
    ref = plain_loop(cfg, runs.train_set, runs.val_set)
    assert len(ref.grad_norms) == 2 * EPOCHS and min(ref.grad_norms) > cfg.optim.grad_clip, ref.grad_norms


class KillOnSecondLoad(Dataset):
    """The wrapped dataset, except that rank ``rank`` dies (SIGKILL, no cleanup) the second time it loads
    row ``row`` (in epoch 2), unless ``marker`` exists; it writes ``marker`` first."""

    def __init__(self, base: Dataset, rank: int, row: int, marker: Path) -> None:
        self.base, self.rank, self.row, self.marker, self.loads = base, rank, row, str(marker), 0

    def __len__(self) -> int:
        return len(self.base)

    def _visit(self, rows: list[int]) -> None:
        if int(os.environ.get("RANK", "-1")) == self.rank and self.row in rows:
            self.loads += 1
            if self.loads == 2 and not Path(self.marker).exists():
                Path(self.marker).write_text("killed")
                os.kill(os.getpid(), signal.SIGKILL)

    def __getitem__(self, i: int) -> dict:
        self._visit([i])
        return self.base[i]

    def __getitems__(self, rows: list[int]) -> list[dict]:
        self._visit(list(rows))
        return self.base.__getitems__(rows)


@pytest.mark.timeout(300)
def test_a_killed_rank_ends_the_job_and_a_restart_resumes_to_the_uninterrupted_result(
    runs: Runs, tmp_path: Path
) -> None:
    """W = 2 with 2 micro-batches: rank 1 is SIGKILLed as it loads step 4's batch (epoch 2, after the
    epoch-1 last.pt): the job fails naming it, the end-of-epoch-1 checkpoint survived, and ``--resume``
    (optimizer state included) ends where a plain loop that micro-batches the same way ends: every
    parameter group's update, every loss logged once, BatchNorm statistics; the restart's messages keep
    the contract."""
    cfg = run_config(runs.world, runs.cache, micro_batches=2)
    # a row of epoch 2's second batch (step 4): its exchange at step 3 proves rank 0 wrote last.pt
    row = epoch_batches(len(runs.train_set), cfg.train.batch_size, cfg.train.seed, 1)[1][0]
    data = KillOnSecondLoad(runs.train_set, 1, row, tmp_path / "killed")
    out = tmp_path / "run"
    t0 = time.monotonic()
    with pytest.raises(DistributedRunError, match="rank 1 of 2 exited"):
        train(cfg, out, data, runs.val_set, nproc=2)
    assert time.monotonic() - t0 < 100 + PG_TIMEOUT_S, "the job outlived its ranks' timeout"
    assert (tmp_path / "killed").exists()
    assert read_checkpoint(out / "last.pt")["step"] == 2  # the end-of-epoch-1 checkpoint survived
    result = train(cfg, out, Recorded(data, tmp_path / "restart"), runs.val_set, resume=True, nproc=2)
    assert result.step == 4 and result.epoch == EPOCHS
    ref = plain_loop(cfg, runs.train_set, runs.val_set, micro_batches=2)
    _assert_trains_like(out, ref, "killed, resumed")
    assert [s for k, s, _ in _losses(out) if k == "train"] == [1, 2, 3, 4], "each step logged once"
    _assert_messages_kept_the_contract(tmp_path / "restart", 2)


@pytest.mark.timeout(300)
def test_one_process_resumed_on_a_dedicated_fusion_rank_trains_what_one_process_trains(
    runs: Runs, tmp_path: Path
) -> None:
    """Epoch 1 in one process, epoch 2 resumed (optimizer state included) by ``train(nproc=3)`` with the
    fusion and the loss on their own rank, clipping at every step, ``gpu.compile`` on: every parameter
    group's update, BatchNorm's statistics and every loss equal a plain loop's; each rank compiled its own
    stages (``gpu.compile_mode`` reaching it); every message kept the contract; the checkpoint of the
    resumed layout loads into one process."""
    cfg = run_config(runs.world, runs.cache, *CLIPPED, "train.max_steps=2")
    out = tmp_path / "run"
    assert train(cfg, out, runs.train_set, runs.val_set).step == 2
    cfg = run_config(runs.world, runs.cache, *CLIPPED, "gpu.compile=true", "gpu.compile_mode=max-autotune",
                     placement=json.dumps("dedicated_fusion"))
    result = train(cfg, out, Recorded(runs.train_set, tmp_path / "ranks"), runs.val_set, resume=True, nproc=3)
    assert result.step == 4 and result.epoch == EPOCHS
    assert all(math.isfinite(result.last_val[k]) for k in ("val_loss", "minADE_5", "minFDE_1"))
    _assert_trains_like(out, plain_loop(cfg, runs.train_set, runs.val_set), "1 process, then W=3 dedicated")
    assert compiled(tmp_path / "ranks") == {0: [("_FusionStage", "max-autotune")],  # the fusion rank
                                            1: [("_BranchStage", "max-autotune")],
                                            2: [("_BranchStage", "max-autotune")]}
    _assert_messages_kept_the_contract(tmp_path / "ranks", 3)
    model, _ = load_run_model(out, "last")  # layout independent: one process loads it
    assert isinstance(model, ParallelNet)


@pytest.mark.timeout(400)
def test_four_ranks_rasterizing_their_own_layers_train_what_one_process_trains(
    runs: Runs, tmp_path: Path
) -> None:
    """W = 4 as 2 branch rows x dp 2 on the mini world, each rank rasterizing only its own row's layers on
    the fly (recorded: the layers of every dataset each rank built): every parameter group's update and
    every training loss equal a plain loop that cuts each batch in 2 (from the cache: the same pixels);
    each dp replica keeps its own BatchNorm statistics, so those (and the validation they give) are not
    compared; every message kept the contract."""
    cfg = run_config(runs.world, None, placement=json.dumps("dp=2"))
    assert not cfg.data.cache
    out = tmp_path / "run"
    result = train(cfg, out, None, Recorded(runs.val_set, tmp_path / "ranks"), nproc=4)
    assert result.step == 4 and result.epoch == EPOCHS
    assert all(math.isfinite(result.last_val[k]) for k in ("val_loss", "minADE_5", "MissRate_5"))
    ref = plain_loop(run_config(runs.world, runs.cache), runs.train_set, runs.val_set, dp=2)
    _assert_trains_like(out, ref, "W=4, 2 branch rows x dp 2", buffers=False, val=False)
    layers = cfg.model.branch_layers
    placement = Placement.from_world(len(layers), 4, dp=2)
    rows = {placement.rank_of(row, col): row for row in range(placement.mesh_rows) for col in range(2)}
    own = {r: [layers[i] for i in placement.branches_of_row(row)] for r, row in rows.items()}
    assert built(tmp_path / "ranks") == {r: [(cfg.data.train_split, own[r]), (cfg.data.val_split, own[r])]
                                         for r in range(4)}
    assert set(own[0]).isdisjoint(own[next(r for r, row in rows.items() if row == 1)])
    _assert_messages_kept_the_contract(tmp_path / "ranks", 4)


def test_a_layout_that_does_not_fit_is_refused_before_any_process_starts(runs: Runs, tmp_path: Path) -> None:
    cases = ((6, {}, "cannot place 4 branches on 6 ranks"),
             (3, {"placement": json.dumps("dp=2")}, "cannot place 4 branches on 3 ranks with dp=2"))
    for nproc, sets, expect in cases:
        with pytest.raises(PlacementError, match=expect) as info:
            train(run_config(runs.world, runs.cache, **sets), tmp_path / "run", runs.train_set, runs.val_set,
                  nproc=nproc)
        assert "Layouts that fit" in str(info.value)
        assert not (tmp_path / "run").exists()


# the job whose writer is killed while it writes last.pt: 4 MobileNetV2 branches at width 1 (a checkpoint of
# about 100 MB with the optimizer's state, so the write lasts long enough to be caught)
_WRITER_JOB = """
import sys
from pathlib import Path
from tests.test_runner import big_config
from launch.training.trainer import train
train(big_config(Path(sys.argv[2]), Path(sys.argv[3]), 1), Path(sys.argv[1]), nproc=2)
"""


def big_config(world: Path, cache: Path, epochs: int) -> RunConfig:
    return run_config(world, cache, "model.width_mult=1.0", f"train.epochs={epochs}")


def _descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (the ranks are the forkserver's children, the job's grandchildren)."""
    kids = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            kids += [int(x) for x in (task / "children").read_text().split()]
    except OSError:  # exited meanwhile
        return []
    return kids + [d for k in kids for d in _descendants(k)]


def _writer_of(pids: list[int], name: str) -> tuple[int, Path] | None:
    """(pid, path) of a process among ``pids`` with a file called ``name`` open."""
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = Path(os.readlink(fd))
                if target.name.startswith(name):
                    return pid, target
        except OSError:  # exited meanwhile
            continue
    return None


@pytest.mark.timeout(400)
@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_a_rank_killed_while_it_writes_last_pt_leaves_only_complete_files(runs: Runs, tmp_path: Path) -> None:
    """SIGKILL the rank that has last.pt's temporary file open (the writer, mid-write): the job fails, every
    file under its final name is complete, and the next run into the folder (resumed if last.pt made it,
    else new) removes the temporary file and trains to the end."""
    import subprocess

    out = tmp_path / "run"
    from tests.settings import subprocess_env

    proc = subprocess.Popen([sys.executable, "-c", _WRITER_JOB, str(out), str(runs.world), str(runs.cache)],
                            env=subprocess_env(), stderr=subprocess.PIPE, text=True, start_new_session=True)
    killed = None
    deadline = time.monotonic() + 240
    while proc.poll() is None and killed is None and time.monotonic() < deadline:
        found = _writer_of(_descendants(proc.pid), ".last.pt.")
        if found is not None:
            os.kill(found[0], signal.SIGKILL)
            killed = found
        time.sleep(0.001)
    try:
        _, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert killed is not None, f"the job ended before last.pt was written:\n{stderr}"
    assert proc.returncode != 0 and "exited with code -9 (signal SIGKILL)" in stderr, stderr
    # under its final name every file is whole: the kill left at most the temporary file
    load_config(str(out / "config.toml"))
    assert [r["kind"] for r in read_jsonl(out / "metrics.jsonl")][-1] == "val"
    assert read_checkpoint(out / "best.pt")["step"] == 2
    resume = (out / "last.pt").exists()
    if resume:  # the rename won the race against the signal
        assert read_checkpoint(out / "last.pt")["step"] == 2
    else:
        assert killed[1].exists(), "neither last.pt nor its temporary file"
    result = train(big_config(runs.world, runs.cache, 2), out, runs.train_set, runs.val_set, resume=resume)
    assert result is not None and result.step == 4
    assert not list(out.glob(".*.tmp")), "the temporary file of the killed writer was left behind"
    assert read_checkpoint(out / "last.pt")["step"] == 4


def test_run_command_kills_what_outlives_its_limit(tmp_path: Path) -> None:
    """The suite's subprocess helper: a command past its limit is a failure, its whole process group gone."""
    with pytest.raises(TimeoutError, match="ran past 1 s"):
        run_command([sys.executable, "-c", "import time; time.sleep(60)"], 1.0)
