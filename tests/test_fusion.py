"""The fusion decoders (fusion/hypothesis_fusion.py) and the branch heads' initial scale."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fusion.hypothesis_fusion import FUSION_DECODERS, HypothesisFusion
from parallel_backbones.branch import Branch, BranchOutput

B, N, KB, K, D = 6, 3, 4, 5, 16


def _hyps(seed: int = 0) -> list[BranchOutput]:
    g = torch.Generator().manual_seed(seed)
    return [BranchOutput(torch.randn(B, KB, 12, 2, generator=g) * 10, torch.randn(B, KB, generator=g),
                         torch.randn(B, D, generator=g)) for _ in range(N)]


def _fusion(decoder: str, perturb: bool = False) -> HypothesisFusion:
    torch.manual_seed(0)
    f = HypothesisFusion(N, K, D, dim=32, heads=4, layers=1, decoder=decoder, num_branch_modes=KB).eval()
    if perturb:  # the zero-initialised heads of mixture/refine/select, as after some training
        heads = (f.score_head,) if decoder == "select" else (f.traj_head, f.logit_head)
        with torch.no_grad():
            for p in (p for h in heads for p in h.parameters()):
                p.normal_(std=0.1)
    return f


def test_refine_starts_as_the_unions_most_probable_hypotheses() -> None:
    hyps = _hyps()
    traj, logits = _fusion("refine")(hyps)
    union_t = torch.cat([h.trajectories for h in hyps], dim=1)  # [B, N*KB, 12, 2]
    union_lp = torch.cat([torch.log_softmax(h.logits, -1) for h in hyps], dim=1)
    lp, top = union_lp.topk(K, dim=1)
    assert torch.equal(traj, union_t[torch.arange(B)[:, None], top])
    assert torch.allclose(logits, lp)


def test_select_starts_as_the_unions_top_k_and_trains_over_every_hypothesis() -> None:
    hyps = _hyps(4)
    f = _fusion("select")
    union_t = torch.cat([h.trajectories for h in hyps], dim=1)
    union_lp = torch.cat([torch.log_softmax(h.logits, -1) for h in hyps], dim=1)
    traj, logits = f(hyps)
    lp, top = union_lp.topk(K, dim=1)
    assert torch.equal(traj, union_t[torch.arange(B)[:, None], top]) and torch.allclose(logits, lp)
    traj_all, scores = f.train()(hyps)  # training mode: all N x K_b, so the loss can rank any of them
    assert torch.equal(traj_all, union_t) and torch.allclose(scores, union_lp)


def test_select_learns_to_put_the_closest_hypothesis_first() -> None:
    """Frozen hypotheses, the target one of each sample's *least* probable hypotheses: trained with the
    fused MTP loss, the select decoder ranks it first (eval mode), so its minADE_1 becomes 0."""
    from fusion.losses import mtp_loss

    hyps = _hyps(5)
    union_t = torch.cat([h.trajectories for h in hyps], dim=1)
    union_lp = torch.cat([torch.log_softmax(h.logits, -1) for h in hyps], dim=1)
    want = union_lp.argmin(1)  # [B]
    target = union_t[torch.arange(B), want]  # [B, 12, 2]
    f = _fusion("select").train()
    opt = torch.optim.Adam(f.parameters(), lr=3e-3)
    for _ in range(150):
        opt.zero_grad()
        traj, logits = f(hyps)
        mtp_loss(traj, logits, target)[0].backward()
        opt.step()
    traj, logits = f.eval()(hyps)
    assert traj.shape == (B, K, 12, 2)
    assert torch.equal(traj[:, 0], target), "the hypothesis equal to the ground truth is ranked first"


def test_mixture_starts_inside_the_hypotheses_hull() -> None:
    hyps = _hyps(1)
    traj, _ = _fusion("mixture")(hyps)
    union_t = torch.cat([h.trajectories for h in hyps], dim=1)
    lo, hi = union_t.amin(1, keepdim=True), union_t.amax(1, keepdim=True)
    assert bool(((traj >= lo - 1e-4) & (traj <= hi + 1e-4)).all())
    # identical hypotheses are reproduced exactly
    one = hyps[0].trajectories[:, :1]
    same = [BranchOutput(one.expand(-1, KB, -1, -1), h.logits, h.feature) for h in hyps]
    traj_same, _ = _fusion("mixture")(same)
    assert torch.allclose(traj_same, hyps[0].trajectories[:, :1].expand(-1, K, -1, -1), atol=1e-4)


@pytest.mark.parametrize("decoder", FUSION_DECODERS)
def test_every_decoder_ignores_the_order_within_a_branch_but_not_the_branch(decoder: str) -> None:
    f = _fusion(decoder, perturb=True)
    hyps = _hyps(2)
    perm = torch.tensor([2, 0, 3, 1])
    shuffled = [BranchOutput(h.trajectories[:, perm], h.logits[:, perm], h.feature) for h in hyps]
    a, b = f(hyps), f(shuffled)
    assert a[0].shape == (B, K, 12, 2) and a[1].shape == (B, K)
    assert torch.allclose(a[0], b[0], atol=1e-4) and torch.allclose(a[1], b[1], atol=1e-5)
    swapped = f([hyps[1], hyps[0], hyps[2]])  # select may pick the same trajectories, scored otherwise
    assert not torch.allclose(a[0], swapped[0], atol=1e-3) or not torch.allclose(a[1], swapped[1], atol=1e-4)


@pytest.mark.parametrize("decoder", ("mixture", "refine"))
def test_zero_initialised_heads_still_learn(decoder: str) -> None:
    """The offset heads start at zero (so no gradient reaches the encoder at step 0); one optimizer step
    later every parameter of the fusion gets a gradient."""
    f = _fusion(decoder).train()
    opt = torch.optim.Adam(f.parameters(), lr=1e-2)
    target = torch.randn(B, 12, 2) * 10
    for _ in range(2):
        opt.zero_grad()
        traj, logits = f(_hyps(3))
        ((traj - target[:, None]).square().mean() + logits.square().mean()).backward()
        opt.step()
    for name, p in f.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


def test_refine_needs_enough_hypotheses_and_decoders_are_named() -> None:
    for decoder in ("refine", "select"):
        with pytest.raises(ValueError, match="at least as many hypotheses as modes"):
            HypothesisFusion(2, 9, D, decoder=decoder, num_branch_modes=4)
    with pytest.raises(ValueError, match="pma"):
        HypothesisFusion(2, 3, D, decoder="attention")


# the state_dict modules of each decoder beside the shared encoder's: what every checkpoint written so far
# holds (the four decoders were one class until the decoders became classes), so each still loads
ENCODER_KEYS = {"embed", "branch_embedding", "feature_proj", "encoder"}
DECODER_KEYS = {"pma": {"pool", "decoder", "traj_head", "logit_head"},
                "mixture": {"pool", "decoder", "traj_head", "logit_head", "mix_q", "mix_k"},
                "refine": {"pool", "decoder", "traj_head", "logit_head"}, "select": {"score_head"}}


@pytest.mark.parametrize("decoder", FUSION_DECODERS)
def test_each_decoder_is_a_class_chosen_by_name_with_the_checkpoints_keys(decoder: str) -> None:
    f = _fusion(decoder)
    assert type(f) is HypothesisFusion.decoders[decoder] and isinstance(f, HypothesisFusion)
    assert f.decoder_kind == decoder
    assert {k.split(".")[0] for k in f.state_dict()} == ENCODER_KEYS | DECODER_KEYS[decoder]
    saved = {k: v + 1 for k, v in f.state_dict().items()}  # a checkpoint of this decoder loads strictly
    g = _fusion(decoder)
    g.load_state_dict(saved)
    assert all(torch.equal(g.state_dict()[k], v) for k, v in saved.items())
    other = next(d for d in FUSION_DECODERS if DECODER_KEYS[d] != DECODER_KEYS[decoder])
    with pytest.raises(RuntimeError, match="Missing key|Unexpected key"):  # another decoder's does not
        _fusion(other).load_state_dict(saved)


def test_scaled_head_init_divides_the_initial_trajectories_only() -> None:
    img = torch.randint(0, 256, (4, 3, 40, 40), dtype=torch.uint8)
    state = torch.randn(4, 3)
    out = {}
    for init in ("default", "scaled"):
        torch.manual_seed(0)
        out[init] = Branch(3, 0.25, 32, traj_scale=10.0, head_init=init).eval()(img, state)
    assert torch.allclose(out["scaled"].trajectories * 10.0, out["default"].trajectories, atol=1e-5)
    assert torch.equal(out["scaled"].logits, out["default"].logits)
    with pytest.raises(ValueError, match="head_init"):
        Branch(3, 0.25, 32, head_init="zeros")


def _line(end_x: float, n: int = 12) -> torch.Tensor:
    """A straight trajectory [T, 2] from the origin to (end_x, 30)."""
    t = torch.linspace(1 / n, 1, n)[:, None]
    return t * torch.tensor([end_x, 30.0])


def _clusters() -> tuple[torch.Tensor, torch.Tensor]:
    """Three hypotheses within 0.3 m of straight (scores 1.0, 0.95, 0.9), one left (1.5), one right (0.5)."""
    traj = torch.stack([_line(0.0), _line(0.2), _line(-0.2), _line(-20.0), _line(20.0)])[None]
    return traj, torch.tensor([[1.0, 0.95, 0.9, 1.5, 0.5]])


def test_coverage_readout_takes_the_mass_the_branches_agree_on_first() -> None:
    from fusion.hypothesis_fusion import greedy_readout

    traj, scores = _clusters()
    assert scores.topk(3).indices[0, 0] == 3  # by score alone: the single 'left' one first
    logits, idx = greedy_readout(traj, scores, 3, "coverage", 2.0)
    # the straight cluster holds about 3 e^1 of the mass against e^1.5: one pick for it, then the others
    assert idx[0, 0] in (0, 1, 2) and idx[0, 1:].tolist() == [3, 4]
    assert bool((logits[:, :-1] >= logits[:, 1:]).all())  # sorting by probability keeps the pick order
    _, idx = greedy_readout(traj, scores, 3, "nms", 2.0)
    assert idx[0].tolist() == [3, 0, 4]  # by score, skipping the straight duplicates
    _, top = greedy_readout(traj, scores, 3, "coverage", 1e-3)  # nothing near another: the top K
    assert top[0].tolist() == scores.topk(3).indices[0].tolist()
    logits, idx = greedy_readout(traj, scores, 5, "nms", 100.0)  # all near: the rest fill in by score
    assert idx[0].tolist() == [3, 0, 1, 2, 4] and bool((logits[:, :-1] > logits[:, 1:]).all())


def test_minade_readout_is_greedy_expected_min_ade_under_the_fused_distribution() -> None:
    from fusion.hypothesis_fusion import greedy_readout

    traj, scores = _clusters()
    logits, idx = greedy_readout(traj, scores, 3, "minade", 1.0)
    assert idx[0].tolist() == [0, 3, 4]  # the straight cluster's medoid (most mass), then left, right
    assert bool((logits[:, :-1] >= logits[:, 1:]).all())
    g = torch.Generator().manual_seed(3)
    traj = torch.randn(4, 9, 12, 2, generator=g).cumsum(2) * 2
    scores = torch.randn(4, 9, generator=g)
    prob = torch.softmax(scores, dim=1)
    ade = (traj[:, :, None] - traj[:, None]).norm(dim=-1).mean(-1)  # [B, M, M]

    def expected(picks: torch.Tensor) -> torch.Tensor:  # sum_j p_j min_(i in picks) ADE(i, j): [B]
        return (ade.gather(1, picks[:, :, None].expand(-1, -1, 9)).amin(1) * prob).sum(1)

    _, idx = greedy_readout(traj, scores, 9, "minade", 1.0)
    assert all(sorted(r.tolist()) == list(range(9)) for r in idx)  # K = M: every hypothesis once
    for b in range(4):  # each pick is the best addition to the picks before it (brute force)
        for k in range(1, 5):
            costs = [float(expected(torch.tensor([[*idx[b, :k - 1].tolist(), c]]).expand(4, -1))[b])
                     for c in range(9) if c not in idx[b, :k - 1].tolist()]
            picked = float(expected(idx[:, :k])[b])
            assert picked == pytest.approx(min(costs), rel=1e-5)


@pytest.mark.parametrize("readout", ("nms", "coverage"))
def test_select_readouts_pick_distinct_hypotheses_of_the_union(readout: str) -> None:
    hyps = _hyps(6)
    f = _fusion("select", perturb=True)
    f.readout, f.radius = readout, 8.0
    traj, logits = f(hyps)
    union_t = torch.cat([h.trajectories for h in hyps], dim=1)  # [B, M, 12, 2]
    match = (traj[:, :, None] - union_t[:, None]).abs().amax(dim=(-1, -2)) == 0  # [B, K, M]
    assert bool(match.any(-1).all())  # every mode is one of the hypotheses
    first = match.float().argmax(-1)
    assert all(len(set(r.tolist())) == K for r in first)  # K different ones
    assert bool((logits[:, :-1] >= logits[:, 1:]).all())
    assert f.train()(hyps)[0].shape[1] == N * KB  # training: every hypothesis, whatever the readout
    with pytest.raises(ValueError, match="readout"):
        HypothesisFusion(N, K, D, decoder="select", num_branch_modes=KB, readout="vote")


def test_readout_settings_are_checked_and_do_not_bind_a_checkpoint() -> None:
    from launch.config import load_config
    from parallel_backbones.checkpoint import CheckpointError, check_arch

    cfg = load_config("study", ["model.fusion_readout=coverage", "model.fusion_radius=1.5"])
    assert cfg.model.fusion_readout == "coverage"
    for bad, match in ((["model.fusion_readout=vote"], "fusion_readout"),
                       (["model.fusion_radius=0"], "fusion_radius"),
                       (["model.fusion_decoder=pma", "model.fusion_readout=nms"], "select decoder")):
        with pytest.raises(ValueError, match=match):
            load_config("study", bad)
    saved = dataclasses.asdict(load_config("study").model)
    saved.pop("fusion_readout")  # a checkpoint written before the readout existed
    check_arch(saved, dataclasses.asdict(cfg.model))  # loads with any readout
    with pytest.raises(CheckpointError, match="fusion_dim"):
        check_arch({**saved, "fusion_dim": 7}, dataclasses.asdict(cfg.model))
