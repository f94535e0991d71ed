"""The branch-parallel fan-in step against a single process, with real gloo processes.

Stand-in branches follow the model's interface exactly (``branch(images [B,3,H,W], state [B,3]) ->
NamedTuple(trajectories [B,K_b,12,2], logits [B,K_b], feature [B,D])``, ``model.fuse(list)``) and
contain BatchNorm, so micro-batching and data parallelism are checked the way the distributed notes
describe: against a single-process reference that splits the batch the same way.
"""

from __future__ import annotations

import json
import math
import os
import signal
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
import torch.distributed as dist
from torch import Tensor, nn

from data.atomic import read_jsonl
from launch.config import RunConfig, load_config
from launch.training.build import load_run_model
from launch.training.trainer import train
from parallel_backbones.checkpoint import read_checkpoint
from parallel_backbones.distributed import DistributedRunError, init_distributed, launch, shutdown_distributed
from parallel_backbones.model import ParallelNet
from parallel_backbones.placement import Placement, PlacementError
from parallel_backbones.runner import FanInEngine
from tests.message_contract import contract_problems, message_count, recording
from tests.settings import repo_pythonpath

PG_TIMEOUT_S = 30.0
N_BRANCHES = 4
K_B, K, D = 2, 3, 8
H = W = 12
STEPS = 3
BATCH = 8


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


def reference_params(n: int, chunks: int, steps: int = STEPS) -> dict[str, Tensor]:
    """Single process; the global batch cut into ``chunks`` pieces the way dp x m cuts it."""
    torch.set_num_threads(1)
    model = make_model(n)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for step in range(steps):
        images, state, target = make_data(step, n=n)
        opt.zero_grad()
        for img, st, tgt in zip(
            *(torch.tensor_split(t, chunks) for t in (images, state, target)), strict=True
        ):
            hyps = [br(img[:, j], st) for j, br in enumerate(model.branches)]
            loss, _ = tiny_loss(model.fuse(hyps), hyps, tgt)
            (loss * img.shape[0] / BATCH).backward()
        opt.step()
    return {k: v.detach().clone() for k, v in model.named_parameters()}


def _worker(
    out_dir: str, n: int, dp: int | None, dedicated: bool, m: int, steps: int, raise_on_rank: int = -1
) -> None:
    env = init_distributed(timeout_s=PG_TIMEOUT_S, device="cpu")
    try:
        torch.set_num_threads(1)
        placement = Placement.from_world(n, env.world_size, dp=dp, dedicated_fusion=dedicated)
        mesh = placement.build_mesh("cpu")
        role = placement.role_from_mesh(mesh)
        if role.rank == raise_on_rank:
            raise RuntimeError(f"deliberate failure on rank {role.rank}")
        engine = FanInEngine(
            make_model(n),
            placement,
            role,
            tiny_loss,
            env.device,
            micro_batches=m,
            dp_group=mesh["dp"].get_group() if placement.dp > 1 else None,
        )
        opt = torch.optim.Adam(engine.parameters(), lr=1e-2)
        with recording(Path(out_dir) / "messages"):  # every message checked against NCCL's contract
            for step in range(steps):
                images, state, target = make_data(step, n=n)
                opt.zero_grad()
                engine.train_step(
                    engine.column_shard(images),
                    engine.column_shard(state),
                    engine.column_shard(target),
                    global_batch=BATCH,
                )
                opt.step()
        torch.save(
            {name: p.detach() for name, p in engine.named_parameters()}, Path(out_dir) / f"rank{role.rank}.pt"
        )
    finally:
        shutdown_distributed()


def _collect(out_dir: Path, world: int) -> list[dict[str, Tensor]]:
    return [torch.load(out_dir / f"rank{r}.pt", weights_only=True) for r in range(world)]


def _assert_matches(per_rank: list[dict[str, Tensor]], ref: dict[str, Tensor]) -> None:
    seen: dict[str, Tensor] = {}
    for params in per_rank:
        for name, value in params.items():
            if name in seen:  # a DDP replica: identical to the first copy
                torch.testing.assert_close(value, seen[name], rtol=0, atol=0, msg=f"replicas differ: {name}")
            seen[name] = value
    assert set(seen) == set(ref), "some parameters were placed on no rank"
    moved = 0
    for name, value in ref.items():
        torch.testing.assert_close(seen[name], value, rtol=0, atol=1e-5, msg=f"parameter {name}")
        moved += 1
    assert moved == len(ref)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("world", "n", "dp", "dedicated", "m"),
    [
        (1, 4, None, False, 1),  # one rank: every branch and the fusion
        (2, 4, None, False, 1),  # two branches a rank
        (3, 4, None, False, 1),  # uneven: 1 + 1 + 2 (lightest on the fusion rank)
        (4, 4, None, False, 1),  # one branch a rank
        (4, 2, None, False, 1),  # hybrid 2 branches x 2 dp (DDP inside each dp group)
        (3, 2, None, True, 1),  # dedicated fusion rank
        (2, 4, None, False, 2),  # GPipe micro-batches
        (4, 2, 2, False, 2),  # hybrid with micro-batches
    ],
)
def test_parameters_match_single_process(
    tmp_path: Path, world: int, n: int, dp: int | None, dedicated: bool, m: int
) -> None:
    launch(_worker, world, (str(tmp_path), n, dp, dedicated, m, STEPS), join_timeout_s=100)
    placement = Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
    ref = reference_params(n, chunks=placement.dp * m)
    per_rank = _collect(tmp_path, world)
    _assert_matches(per_rank, ref)
    assert contract_problems(tmp_path / "messages") == []
    assert (message_count(tmp_path / "messages") > 0) == (placement.mesh_rows > 1)
    # the step really trained: parameters moved away from their initialisation
    init = dict(make_model(n).named_parameters())
    assert any((ref[k] - init[k].detach()).abs().max() > 1e-3 for k in ref)


@pytest.mark.timeout(60)
def test_micro_batched_differs_from_full_batch_with_batchnorm(tmp_path: Path) -> None:
    """Guard for the test above: BatchNorm makes m=2 a different computation, so the reference must
    micro-batch the same way (otherwise the equality tests could not tell the two apart)."""
    a, b = reference_params(4, 1, steps=1), reference_params(4, 2, steps=1)
    assert max((a[k] - b[k]).abs().max().item() for k in a) > 1e-5


@pytest.mark.timeout(60)
def test_rank_that_raises_fails_every_rank(tmp_path: Path) -> None:
    with pytest.raises(DistributedRunError, match="deliberate failure on rank 1"):
        launch(_worker, 2, (str(tmp_path), 4, None, False, 1, STEPS, 1), join_timeout_s=50)


@pytest.mark.timeout(60)
def test_bad_layout_is_refused_before_work(tmp_path: Path) -> None:
    with pytest.raises(DistributedRunError, match="cannot place 4 branches on 3 ranks with dp=2"):
        launch(_worker, 3, (str(tmp_path), 4, 2, False, 1, STEPS), join_timeout_s=50)
    assert not list(tmp_path.glob("rank*.pt"))


def _infer_worker(out_dir: str, n: int) -> None:
    env = init_distributed(timeout_s=PG_TIMEOUT_S, device="cpu")
    try:
        torch.set_num_threads(1)
        placement = Placement.from_world(n, env.world_size)
        role = placement.role_from_mesh(placement.build_mesh("cpu"))
        engine = FanInEngine(make_model(n), placement, role, None, env.device).eval()
        images, state, _ = make_data(0, n=n)
        with recording(Path(out_dir) / "messages"):
            out = engine.infer(images, state)
        assert (out is None) == (not role.is_fusion)
        if out is not None:
            torch.save({"traj": out[0], "logits": out[1]}, Path(out_dir) / "infer.pt")
        dist.barrier()
    finally:
        shutdown_distributed()


@pytest.mark.timeout(60)
def test_inference_matches_single_process(tmp_path: Path) -> None:
    launch(_infer_worker, 3, (str(tmp_path), 4), join_timeout_s=50)
    got = torch.load(tmp_path / "infer.pt", weights_only=True)
    assert message_count(tmp_path / "messages") > 0 and contract_problems(tmp_path / "messages") == []
    model = make_model(4).eval()
    images, state, _ = make_data(0)
    with torch.no_grad():
        traj, logits = model.fuse([br(images[:, j], state) for j, br in enumerate(model.branches)])
    torch.testing.assert_close(got["traj"], traj, rtol=0, atol=1e-5)
    torch.testing.assert_close(got["logits"], logits, rtol=0, atol=1e-5)


# ============================================================ the real ParallelNet through the trainer's loop
class SyntheticScenes(torch.utils.data.Dataset):
    """In-memory items with the ``PredictionDataset`` layout (images uint8 [N, 3, H, W], state, target)."""

    def __init__(
        self, n: int, branches: int, size: int = 32, seed: int = 0, kill: tuple[int, int, str] | None = None
    ):
        g = torch.Generator().manual_seed(seed)
        self.images = torch.randint(0, 256, (n, branches, 3, size, size), generator=g, dtype=torch.uint8)
        self.state = torch.randn(n, 3, generator=g)
        self.target = torch.cumsum(torch.randn(n, 12, 2, generator=g), dim=1)
        self.kill = kill  # (rank, item, marker file): that rank dies (SIGKILL) the 2nd time it loads the item
        self.loads = 0

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int) -> dict:
        if self.kill is not None and int(os.environ.get("RANK", "-1")) == self.kill[0] and i == self.kill[1]:
            marker = Path(self.kill[2])
            self.loads += 1
            if self.loads == 2 and not marker.exists():  # in epoch 2, after the epoch-1 checkpoint
                marker.write_text("killed")
                os.kill(os.getpid(), signal.SIGKILL)
        return {
            "images": self.images[i],
            "state": self.state[i],
            "state_valid": torch.ones(3, dtype=torch.bool),
            "target": self.target[i],
            "instance_token": f"i{i}",
            "sample_token": f"s{i}",
        }


def tiny_config(*extra: str, **dist: object) -> RunConfig:
    overrides = ["raster.image_size=32", "train.epochs=2", f"dist.timeout_s={PG_TIMEOUT_S}"]
    overrides += [*extra, *(f"dist.{k}={v}" for k, v in dist.items())]
    return load_config("tiny", overrides)  # the tiny preset (launch/presets/tiny.toml) at 32 px


def _final_params(run: Path) -> dict[str, Tensor]:
    return read_checkpoint(run / "last.pt")["model"]


@pytest.fixture(scope="module")
def single_process_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("single") / "run"
    data = SyntheticScenes(24, 4)
    train(tiny_config(), out, data, SyntheticScenes(8, 4, seed=1))
    return out


@pytest.mark.timeout(400)
@pytest.mark.parametrize("nproc", [3])  # uneven: {0}+fusion, {1}, {2,3}; 4 ranks: the mini-world test
def test_parallelnet_training_equals_the_single_process_trainer(
    tmp_path: Path, single_process_run: Path, nproc: int
) -> None:
    out = tmp_path / "run"
    result = train(tiny_config(), out, SyntheticScenes(24, 4), SyntheticScenes(8, 4, seed=1), nproc=nproc)
    ref, got = _final_params(single_process_run), _final_params(out)
    assert set(got) == set(ref)
    for name in ref:
        torch.testing.assert_close(got[name], ref[name], rtol=0, atol=1e-5, msg=f"{name} ({nproc} ranks)")
    # the run folder is the trainer's: config, metrics (one writer), best and last checkpoints
    records = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    ref_records = [json.loads(x) for x in (single_process_run / "metrics.jsonl").read_text().splitlines()]
    assert [r["kind"] for r in records] == [r["kind"] for r in ref_records]
    for r, q in zip(records, ref_records, strict=True):
        key = "loss" if r["kind"] == "train" else "val_loss"
        assert r[key] == pytest.approx(q[key], abs=1e-4)
    val = [r for r in records if r["kind"] == "val"][-1]
    assert all(math.isfinite(val[k]) for k in ("val_loss", "minADE_5", "minFDE_1"))
    assert result.step == 6 and result.epoch == 2
    # the checkpoint is layout independent: it loads into a single-process model
    model, _ = load_run_model(out, "last")
    assert isinstance(model, ParallelNet)


@pytest.mark.timeout(400)
def test_killed_rank_fails_the_job_and_a_restart_resumes_to_the_same_parameters(
    tmp_path: Path, single_process_run: Path
) -> None:
    out = tmp_path / "run"
    data = SyntheticScenes(24, 4, kill=(1, 5, str(tmp_path / "killed")))  # rank 1 dies in epoch 2
    val = SyntheticScenes(8, 4, seed=1)
    with pytest.raises(DistributedRunError, match="rank 1 of 2 exited"):
        train(tiny_config(), out, data, val, nproc=2)
    assert (tmp_path / "killed").exists()
    assert read_checkpoint(out / "last.pt")["step"] == 3  # the end-of-epoch-1 checkpoint survived
    result = train(tiny_config(), out, data, val, resume=True, nproc=2)
    assert result.step == 6
    ref, got = _final_params(single_process_run), _final_params(out)
    for name in ref:
        torch.testing.assert_close(got[name], ref[name], rtol=0, atol=1e-5, msg=name)
    steps = [
        json.loads(x)["step"]
        for x in (out / "metrics.jsonl").read_text().splitlines()
        if json.loads(x)["kind"] == "train"
    ]
    assert steps == [1, 2, 3, 4, 5, 6], "metrics.jsonl must hold each step once after the restart"


# ----------------------------------------------- the real ParallelNet in every kind of layout, clipped
SGD_CLIPPED = ("optim.name=sgd", "optim.lr=0.01", "optim.momentum=0.9", "optim.grad_clip=0.5")


def _one_rank_run(cfg: RunConfig, out: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """``run_rank`` as the only rank of a job, in this process: the runner's engine at W = 1, which cuts a
    batch into ``dist.micro_batches`` pieces as the multi-rank layouts do (the reference they equal)."""
    from launch.training.trainer import run_rank
    from parallel_backbones.distributed import free_port

    with monkeypatch.context() as m:
        for key, value in (("RANK", "0"), ("LOCAL_RANK", "0"), ("WORLD_SIZE", "1"), ("LOCAL_WORLD_SIZE", "1"),
                           ("MASTER_ADDR", "127.0.0.1"), ("MASTER_PORT", str(free_port()))):
            m.setenv(key, value)
        run_rank(cfg, out, SyntheticScenes(24, 4), SyntheticScenes(8, 4, seed=1))
    torch.set_num_threads(1)
    return out


def _losses(run: Path) -> list[tuple[int, float]]:
    """(step, training loss or validation loss) of each record of a run's metrics.jsonl."""
    return [(r["step"], r.get("loss", r.get("val_loss"))) for r in read_jsonl(run / "metrics.jsonl")]


@pytest.mark.timeout(900)
def test_the_real_parallelnet_trains_what_one_process_trains_in_every_layout(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """W = 2, 3 and 4: micro-batches, a dedicated fusion rank and dp = 2, each with gradient clipping
    (SGD, where clipping changes every step): the parameters after 2 epochs equal one process's, which cuts
    the batch the same way (W = 1 with dp x m micro-batches; BatchNorm sees each piece alone). Outside
    data parallelism the whole state (BatchNorm's running statistics too) and the losses are equal; with
    dp = 2 each replica keeps its own running statistics, so the parameters are compared."""
    data, val = SyntheticScenes(24, 4), SyntheticScenes(8, 4, seed=1)
    one = tmp_path / "one"
    train(tiny_config(*SGD_CLIPPED), one, data, val)
    unclipped = tmp_path / "unclipped"
    train(tiny_config(*SGD_CLIPPED[:-1]), unclipped, data, val)
    ref, free = _final_params(one), _final_params(unclipped)
    assert max((ref[k].float() - free[k].float()).abs().max().item() for k in ref) > 1e-3, "no clipping"
    m2 = _one_rank_run(tiny_config(*SGD_CLIPPED, micro_batches=2), tmp_path / "m2", monkeypatch)
    params = {name for name, _ in load_run_model(one, "last")[0].named_parameters()}
    layouts = [  # (label, ranks, dist placement, reference run, whole state)
        ("W=2, 2 micro-batches", 2, "micro_batches=2", m2, True),
        ("W=3, a dedicated fusion rank", 3, "dedicated_fusion", one, True),
        ("W=4, 2 branch rows x dp 2", 4, "dp=2", m2, False),
    ]
    for i, (label, nproc, placement, reference, whole) in enumerate(layouts):
        out = tmp_path / f"layout{i}"
        train(tiny_config(*SGD_CLIPPED, placement=json.dumps(placement)), out, data, val, nproc=nproc)
        want, got = _final_params(reference), _final_params(out)
        names = set(want) if whole else params
        assert names <= set(got), label
        for name in sorted(names):
            torch.testing.assert_close(got[name], want[name], rtol=0, atol=1e-5, msg=f"{name} ({label})")
        if whole:
            losses, ref_losses = _losses(out), _losses(reference)
            assert [s for s, _ in losses] == [s for s, _ in ref_losses], label
            for (_, a), (_, b) in zip(losses, ref_losses, strict=True):
                assert a == pytest.approx(b, abs=1e-4), label


# the job whose writer is killed while it writes last.pt: 4 MobileNetV2 branches at width 1 (a checkpoint of
# about 100 MB with the optimizer's state, so the write lasts long enough to be caught)
_WRITER_JOB = """
import sys
from pathlib import Path
from tests.test_runner import SyntheticScenes, big_config
from launch.training.trainer import train
train(big_config(), Path(sys.argv[1]), SyntheticScenes(24, 4), SyntheticScenes(8, 4, seed=1), nproc=2)
"""


def big_config() -> RunConfig:
    cfg = tiny_config()
    cfg.model.width_mult = 1.0
    cfg.train.epochs = 1
    return cfg.validate()


def _children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids += [int(x) for x in (task / "children").read_text().split()]
    return kids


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
def test_a_rank_killed_while_it_writes_last_pt_leaves_only_complete_files(tmp_path: Path) -> None:
    """SIGKILL the rank that has last.pt's temporary file open (the writer, mid-write): the job fails, every
    file under its final name is complete, and the next run into the folder (resumed if last.pt made it,
    else new) removes the temporary file and trains to the end."""
    import subprocess
    import sys
    import time

    from data.atomic import read_jsonl

    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": repo_pythonpath(), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _WRITER_JOB, str(out)], env=env, stderr=subprocess.PIPE,
                            text=True)
    killed = None
    while proc.poll() is None and killed is None:
        found = _writer_of(_children(proc.pid), ".last.pt.")
        if found is not None:
            os.kill(found[0], signal.SIGKILL)
            killed = found
        time.sleep(0.001)
    _, stderr = proc.communicate(timeout=120)
    assert killed is not None, f"the job ended before last.pt was written:\n{stderr}"
    assert proc.returncode != 0 and "exited with code -9 (signal SIGKILL)" in stderr, stderr
    # under its final name every file is whole: the kill left at most the temporary file
    load_config(str(out / "config.toml"))
    assert [r["kind"] for r in read_jsonl(out / "metrics.jsonl")][-1] == "val"
    assert read_checkpoint(out / "best.pt")["step"] == 3
    resume = (out / "last.pt").exists()
    if resume:  # the rename won the race against the signal
        assert read_checkpoint(out / "last.pt")["step"] == 3
    else:
        assert killed[1].exists(), "neither last.pt nor its temporary file"
    cfg = big_config()
    cfg.train.epochs = 2
    result = train(cfg, out, SyntheticScenes(24, 4), SyntheticScenes(8, 4, seed=1), resume=resume)
    assert result is not None and result.step == 6
    assert not list(out.glob(".*.tmp")), "the temporary file of the killed writer was left behind"
    assert read_checkpoint(out / "last.pt")["step"] == 6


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


@pytest.mark.timeout(30)
def test_bad_layout_refused_before_any_process_starts(tmp_path: Path) -> None:
    with pytest.raises(PlacementError, match="cannot place 4 branches on 6 ranks"):
        train(tiny_config(), tmp_path / "run", SyntheticScenes(8, 4), SyntheticScenes(8, 4), nproc=6)
    assert not (tmp_path / "run").exists()


@pytest.mark.timeout(600)
def test_four_rank_run_on_the_mini_world(tmp_path: Path, mini_world: Path) -> None:
    """The real data path: each rank rasterizes only its own branch's layer; metrics are finite."""
    cfg = load_config("quick", [
        f"data.dataroot={json.dumps(str(mini_world))}", "data.version=v1.0-mini", "data.max_train_samples=16",
        "data.max_val_samples=8", "raster.image_size=50", "model.width_mult=0.25", "model.hidden=16",
        "model.fusion_dim=16", "model.fusion_heads=2", "model.num_modes=3", "model.num_branch_modes=2",
        "train.batch_size=8", "train.epochs=1", "train.progress=false", "train.device=cpu",
        f"dist.timeout_s={PG_TIMEOUT_S}",
    ])
    result = train(cfg, tmp_path / "run", nproc=4)
    assert result.step == 2 and result.epoch == 1
    assert all(math.isfinite(result.last_val[k]) for k in ("val_loss", "minADE_5", "minFDE_1", "MissRate_5"))
    model, _ = load_run_model(tmp_path / "run", "best")
    assert isinstance(model, ParallelNet) and len(model.branches) == 4
