"""Branch, Set Transformer, ParallelNet, the devkit baselines' adapters and checkpoints."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from nuscenes.prediction.models.covernet import ConstantLatticeLoss

from fusion.hypothesis_fusion import greedy_readout
from fusion.set_transformer import ISAB, MAB, PMA, SAB
from launch.config import ConfigError, load_config
from parallel_backbones.baselines import (
    CoverNetAdapter,
    MTPAdapter,
    greedy_epsilon_cover,
    trajectory_distance_max,
)
from parallel_backbones.branch import Branch, BranchOutput
from parallel_backbones.checkpoint import (
    CheckpointError,
    atomic_torch_save,
    load_checkpoint,
    load_optimizer_state_by_name,
    make_checkpoint,
    optimizer_state_by_name,
)
from parallel_backbones.config import ModelConfig
from parallel_backbones.model import ParallelNet, build_model

S = 40  # small raster for speed
FULL = "drivable+lane+ped_crossing+walkway+agents"


def _cfg(**kw) -> ModelConfig:
    base = dict(branch_layers=["drivable+lane", "agents", "lane"], num_modes=5, num_branch_modes=4,
                image_size=S, width_mult=0.25, hidden=32, fusion_dim=32, fusion_heads=4, fusion_layers=1)
    base.update(kw)
    cfg = ModelConfig(**base)
    cfg.validate()
    return cfg


def _inputs(b: int, n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randint(0, 256, (b, n, 3, S, S), dtype=torch.uint8, generator=g),
            torch.randn(b, 3, generator=g))


def test_set_transformer_blocks() -> None:
    torch.manual_seed(0)
    x = torch.randn(3, 7, 16)
    perm = torch.randperm(7)
    sab, isab, pma = SAB(16, 16, 4), ISAB(16, 16, 4, num_inducing=3), PMA(16, 5, 4)
    assert sab(x).shape == (3, 7, 16) and isab(x).shape == (3, 7, 16)
    assert torch.allclose(sab(x)[:, perm], sab(x[:, perm]), atol=1e-5), "SAB is permutation-equivariant"
    assert torch.allclose(isab(x)[:, perm], isab(x[:, perm]), atol=1e-5), "ISAB is permutation-equivariant"
    assert pma(x).shape == (3, 5, 16) and pma(x[:, :2]).shape == (3, 5, 16), "PMA: k outputs for any set size"
    assert torch.allclose(pma(x), pma(x[:, perm]), atol=1e-5), "PMA is permutation-invariant"
    assert MAB(8, 12, 16, 2)(torch.randn(2, 3, 8), torch.randn(2, 9, 12)).shape == (2, 3, 16)
    with pytest.raises(ValueError, match="divisible"):
        MAB(8, 8, 10, 4)


def test_branch_output_shapes_and_uint8_normalisation() -> None:
    torch.manual_seed(0)
    br = Branch(num_modes=3, width_mult=0.25, hidden=16).eval()
    img, state = _inputs(2, 1)
    out = br(img[:, 0], state)
    assert isinstance(out, BranchOutput)
    assert out.trajectories.shape == (2, 3, 12, 2) and out.logits.shape == (2, 3)
    assert out.feature.shape == (2, br.feature_dim) and br.feature_dim == 1280
    same = br(img[:, 0].float() / 255.0, state)
    assert torch.allclose(out.trajectories, same.trajectories, atol=1e-5)
    with pytest.raises(TypeError, match="uint8"):
        br(img[:, 0].long(), state)


def test_parallelnet_forward_hypotheses_and_fuse() -> None:
    torch.manual_seed(0)
    model = ParallelNet(_cfg()).eval()
    img, state = _inputs(2, 3)
    traj, logits, hyps = model.forward_with_hypotheses(img, state)
    assert traj.shape == (2, 5, 12, 2) and logits.shape == (2, 5)
    assert len(model.branches) == 3 and len(hyps) == 3
    assert all(h.trajectories.shape == (2, 4, 12, 2) for h in hyps)
    t2, l2 = model.fuse(hyps)
    assert torch.equal(t2, traj) and torch.equal(l2, logits)
    t3, l3 = model(img, state)
    assert torch.allclose(t3, traj) and torch.allclose(l3, logits)
    # each state_dict key lives under branches.{i}.* or fusion.*
    assert all(k.startswith(("branches.", "fusion.")) for k in model.state_dict())


def test_fusion_is_invariant_to_the_order_of_a_branchs_hypotheses() -> None:
    torch.manual_seed(0)
    model = ParallelNet(_cfg()).eval()
    img, state = _inputs(2, 3)
    _, _, hyps = model.forward_with_hypotheses(img, state)
    perm = torch.tensor([2, 0, 3, 1])
    shuffled = [BranchOutput(h.trajectories[:, perm], h.logits[:, perm], h.feature) for h in hyps]
    a, b = model.fuse(hyps), model.fuse(shuffled)
    assert torch.allclose(a[0], b[0], atol=1e-4) and torch.allclose(a[1], b[1], atol=1e-5)
    # ... but not to which branch a hypothesis came from (branch embeddings)
    swapped = model.fuse([hyps[1], hyps[0], hyps[2]])
    assert not torch.allclose(a[0], swapped[0], atol=1e-4)


def test_gradients_reach_every_branch_and_the_fusion() -> None:
    torch.manual_seed(0)
    model = ParallelNet(_cfg(fusion_inducing=4))
    img, state = _inputs(4, 3)
    traj, logits = model(img, state)
    (traj.square().mean() + logits.square().mean()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
    for i in range(3):
        assert float(model.branches[i].backbone.features[0][0].weight.grad.abs().sum()) > 0


def test_bad_model_input_and_config_are_named() -> None:
    model = ParallelNet(_cfg())
    img, state = _inputs(2, 2)
    with pytest.raises(ValueError, match="2 layers but the model has 3 branches"):
        model(img, state)
    with pytest.raises(ConfigError, match="branch_layers is empty"):
        load_config("quick", ["model.branch_layers=[]"])
    with pytest.raises(ConfigError, match="road"):
        load_config("quick", ['model.branch_layers=["drivable", "road"]'])
    with pytest.raises(ConfigError, match="at most|1 to 25"):
        load_config("quick", ["model.num_modes=26"])
    with pytest.raises(ConfigError, match="exactly one image"):
        load_config("quick", ["model.arch=mtp"])


def test_mtp_adapter_is_the_devkit_model() -> None:
    torch.manual_seed(0)
    cfg = _cfg(arch="mtp", branch_layers=[FULL], num_modes=4)
    model = build_model(cfg)
    assert isinstance(model, MTPAdapter)
    img, state = _inputs(3, 1)
    model.eval()
    traj, logits = model(img, state)
    raw = model.mtp(img[:, 0].float() / 255, state)  # the devkit's own output: [traj..., probabilities]
    assert traj.shape == (3, 4, 12, 2)
    assert torch.allclose(traj.reshape(3, -1), raw[:, :-4])
    assert torch.allclose(logits.softmax(-1), raw[:, -4:], atol=1e-6)
    with pytest.raises(ValueError, match="one image"):
        model(_inputs(3, 2)[0], state)
    # another readout reorders the same modes (the devkit scores the top 5 of the new order)
    model.config = dataclasses.replace(cfg, fusion_readout="minade")
    traj2, logits2 = model(img, state)
    same = (traj2[:, :, None] - traj[:, None]).abs().amax(dim=(-1, -2)) == 0  # [B, K, K]
    assert bool(same.any(-1).all()) and bool(same.any(-2).all())  # a permutation of the modes
    assert bool((logits2[:, :-1] >= logits2[:, 1:]).all())
    ref, order = greedy_readout(traj, logits, 4, "minade", cfg.fusion_radius)
    assert torch.equal(traj2, traj[torch.arange(3)[:, None], order]) and torch.allclose(logits2, ref)


def test_mtp_with_more_candidates_trains_them_all_and_reads_out_k() -> None:
    torch.manual_seed(0)
    cfg = _cfg(arch="mtp", branch_layers=[FULL], num_modes=3, num_candidates=8)
    model = build_model(cfg)
    img, state = _inputs(4, 1)
    traj, logits = model(img, state)  # training mode: every candidate, for the winner-takes-all loss
    assert traj.shape == (4, 8, 12, 2) and logits.shape == (4, 8)
    model.eval()
    raw = model.mtp(img[:, 0].float() / 255, state)
    cand = raw[:, :-8].reshape(4, 8, 12, 2)
    for readout in ("top", "minade"):
        model.config = dataclasses.replace(cfg, fusion_readout=readout)
        traj_k, logits_k = model(img, state)
        assert traj_k.shape == (4, 3, 12, 2) and logits_k.shape == (4, 3)
        ref_logits, pick = (raw[:, -8:].log().topk(3, dim=1) if readout == "top"
                            else greedy_readout(cand, raw[:, -8:].log(), 3, readout, cfg.fusion_radius))
        assert torch.equal(traj_k, cand[torch.arange(4)[:, None], pick])
        assert torch.allclose(logits_k, ref_logits, atol=1e-5)
    with pytest.raises(ValueError, match="num_candidates"):
        _cfg(arch="mtp", branch_layers=[FULL], num_modes=3, num_candidates=2)
    with pytest.raises(ValueError, match="num_branch_modes instead"):
        _cfg(num_candidates=20)


def test_model_cost_counts_parameters_flops_and_candidates() -> None:
    from parallel_backbones.cost import config_cost, model_cost

    torch.manual_seed(0)
    pn = ParallelNet(_cfg(fusion_decoder="select"))
    before = {k: v.clone() for k, v in pn.state_dict().items()}
    pn.eval()
    cost = model_cost(pn, S)
    assert not pn.training and all(torch.equal(v, before[k]) for k, v in pn.state_dict().items())
    assert all(p.grad is None for p in pn.parameters())
    assert cost.parameters == sum(p.numel() for p in pn.parameters()) and cost.candidates == 3 * 4
    mtp = config_cost(_cfg(arch="mtp", branch_layers=[FULL], num_candidates=12))
    assert mtp.candidates == 12 and 0 < mtp.train_flops_per_sample < cost.train_flops_per_sample
    cov = config_cost(_cfg(arch="covernet", branch_layers=[FULL], fusion_readout="minade",
                           num_candidates=12), lattice_size=50)
    assert (cov.candidates, cov.lattice_size) == (12, 50)
    assert config_cost(_cfg(arch="covernet", branch_layers=[FULL]), lattice_size=50).candidates == 50


def test_greedy_epsilon_cover() -> None:
    g = torch.Generator().manual_seed(0)
    steps = torch.arange(1, 13).float()
    speed = 1 + 10 * torch.rand(400, 1, generator=g)
    curv = 0.6 * torch.randn(400, 1, generator=g)
    h = curv * steps / 12
    fut = (torch.stack([torch.sin(h), torch.cos(h)], -1) * (speed * 0.5)[..., None]).cumsum(1)
    sizes = []
    for eps in (2.0, 4.0, 8.0):
        lat = greedy_epsilon_cover(fut, eps)
        d = trajectory_distance_max(fut, lat)
        assert bool((d.min(dim=1).values <= eps + 1e-5).all()), f"every future within {eps} m of the set"
        member = trajectory_distance_max(lat, fut).min(dim=1).values
        assert bool((member == 0).all()), "members are training futures"
        sizes.append(len(lat))
    assert sizes[0] > sizes[1] > sizes[2] >= 1
    with pytest.raises(ValueError, match="eps"):
        greedy_epsilon_cover(fut, 0.0)


def test_covernet_adapter_and_lattice_loss_match_the_devkit() -> None:
    torch.manual_seed(0)
    lattice = greedy_epsilon_cover(torch.randn(300, 12, 2).cumsum(1) * 2, 4.0)
    cfg = _cfg(arch="covernet", branch_layers=[FULL], num_modes=6)
    model = build_model(cfg, lattice)
    assert isinstance(model, CoverNetAdapter)
    img, state = _inputs(5, 1)
    target = torch.randn(5, 12, 2).cumsum(1) * 2
    logits = model.lattice_logits(img, state) + torch.randn(5, len(lattice))  # devkit logits are ReLU'd
    ours, _ = model.lattice_loss(logits, target)
    ref = ConstantLatticeLoss(lattice)(logits, target.unsqueeze(1))
    assert float(ours.detach()) == pytest.approx(float(ref.detach()), abs=1e-5)
    model.eval()
    traj, top = model(img, state)
    all_logits = model.lattice_logits(img, state)
    assert traj.shape == (5, 6, 12, 2) and top.shape == (5, 6)
    assert torch.allclose(top, all_logits.topk(6, dim=1).values)
    # another readout: K of the 8 K most likely members, as greedy_readout picks them
    model.config = dataclasses.replace(cfg, fusion_readout="minade")
    traj2, top2 = model(img, state)
    cand, idx = all_logits.topk(min(len(lattice), 48), dim=1)
    ref, pick = greedy_readout(lattice[idx], cand, 6, "minade", cfg.fusion_radius)
    assert torch.equal(traj2, lattice[idx.gather(1, pick)]) and torch.allclose(top2, ref)
    with pytest.raises(ValueError, match="trajectory set"):
        build_model(cfg)


def test_checkpoint_roundtrip_and_name_keyed_optimizer(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = _cfg()
    model = ParallelNet(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    img, state = _inputs(2, 3)
    for _ in range(2):
        opt.zero_grad()
        model(img, state)[0].square().mean().backward()
        opt.step()
    arch = dataclasses.asdict(cfg)
    path = atomic_torch_save(make_checkpoint(model, arch, opt, step=2, epoch=0), tmp_path / "c.pt")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pt"], "no temporary file left behind"
    raw = torch.load(path, weights_only=True)
    assert raw["step"] == 2 and raw["format"] and raw["arch"] == arch
    assert all(isinstance(k, str) for k in raw["optimizer"]["state"]), "optimizer state keyed by name"

    fresh = ParallelNet(cfg)
    fresh_opt = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    load_checkpoint(path, fresh, arch, fresh_opt)
    for m, o in ((model, opt), (fresh, fresh_opt)):  # one more identical step
        o.zero_grad()
        m(img, state)[0].square().mean().backward()
        o.step()
    for (n, a), (_, b) in zip(model.state_dict().items(), fresh.state_dict().items(), strict=True):
        assert torch.equal(a, b), n

    # a process holding one branch only (another layout) loads its part by name
    part = ParallelNet(cfg).branches[1]
    named = [(f"branches.1.{n}", p) for n, p in part.named_parameters()]
    part_opt = torch.optim.Adam(part.parameters(), lr=1e-3)
    load_optimizer_state_by_name(part_opt, optimizer_state_by_name(opt, model.named_parameters()), named)
    p0 = next(iter(part.parameters()))
    ref = opt.state[model.branches[1].backbone.features[0][0].weight]["exp_avg"]
    assert torch.equal(part_opt.state[p0]["exp_avg"], ref)


def test_checkpoint_errors(tmp_path: Path) -> None:
    cfg = _cfg()
    model = ParallelNet(cfg)
    path = atomic_torch_save(make_checkpoint(model, dataclasses.asdict(cfg)), tmp_path / "c.pt")
    other = _cfg(num_modes=6)
    with pytest.raises(CheckpointError, match="num_modes: checkpoint 5 vs model 6"):
        load_checkpoint(path, ParallelNet(other), dataclasses.asdict(other))
    with pytest.raises(CheckpointError, match="weights do not fit"):
        load_checkpoint(path, ParallelNet(other))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    # a checkpoint written before a model field existed loads as that field's value then
    old = torch.load(path, weights_only=True)
    del old["arch"]["num_candidates"]
    torch.save(old, tmp_path / "old.pt")
    load_checkpoint(tmp_path / "old.pt", ParallelNet(cfg), dataclasses.asdict(cfg))
    torch.save({"weights": np.zeros(1).tolist()}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="format"):
        load_checkpoint(tmp_path / "foreign.pt")
