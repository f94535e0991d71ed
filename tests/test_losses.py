"""The vectorised MTP loss against the devkit's MTPLoss, the angle-scaled weight, and total_loss."""

from __future__ import annotations

import math
from typing import NamedTuple

import pytest
import torch
from nuscenes.prediction.models.mtp import MTPLoss

from fusion.losses import (
    LossConfig,
    angle_weights,
    best_modes,
    end_point_angles,
    hit_targets,
    mtp_loss,
    mtp_loss_terms,
    soft_targets,
    total_loss,
)

T = 12
pytestmark = pytest.mark.filterwarnings("ignore:Converting a tensor with requires_grad=True")


def _batch(b: int, k: int, seed: int, spread: float = 0.4) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Targets of varied headings/speeds; modes = target rotated by a few degrees (some within the 5 degree
    threshold, some not) plus noise, so both the angle rule and the distance rule matter."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(1, T + 1, dtype=torch.float32)
    speed = 0.2 + 8 * torch.rand(b, 1, generator=g)
    curv = 0.3 * torch.randn(b, 1, generator=g)
    heading = curv * steps / T
    target = torch.stack([torch.sin(heading), torch.cos(heading)], -1) * (speed * 0.5).unsqueeze(-1)
    target = target.cumsum(1)
    rot = torch.deg2rad(torch.randn(b, k, generator=g) * 6)  # ~half of the modes within 5 degrees
    c, s = torch.cos(rot)[..., None, None], torch.sin(rot)[..., None, None]
    x, y = target[:, None, :, 0:1], target[:, None, :, 1:2]
    modes = torch.cat([c * x - s * y, s * x + c * y], -1) * (1 + 0.2 * torch.randn(b, k, 1, 1, generator=g))
    modes = modes + spread * torch.randn(b, k, T, 2, generator=g)
    logits = torch.randn(b, k, generator=g)
    return modes, logits, target


def _devkit_choice(dev: MTPLoss, modes: torch.Tensor, target: torch.Tensor) -> tuple[list[int], list[bool]]:
    """The devkit's best mode per sample and whether it was chosen at random (no mode within threshold)."""
    best, random_pick = [], []
    for i in range(modes.shape[0]):
        angles = dev._compute_angles_from_ground_truth(target[i:i + 1], modes[i])
        random_pick.append(not any(a <= dev.angle_threshold for a, _ in angles))
        best.append(dev._compute_best_mode(angles, target[i:i + 1], modes[i]))
    return best, random_pick


@pytest.mark.parametrize("k,seed", [(12, 0), (12, 1), (3, 2), (1, 3), (25, 4)])
def test_best_mode_and_value_match_devkit(k: int, seed: int) -> None:
    modes, logits, target = _batch(96, k, seed)
    dev = MTPLoss(k)
    dev_best, dev_random = _devkit_choice(dev, modes, target)
    ours, qualified = best_modes(modes, target)
    det = torch.tensor([not r for r in dev_random])
    assert det.sum() >= 20, "the batch must exercise the deterministic rule"
    assert torch.equal(qualified, det)
    assert torch.equal(ours[det], torch.tensor(dev_best)[det])

    # value and gradient on the samples where the devkit's choice is not random
    m = modes[det].clone().requires_grad_()
    lg = logits[det].clone().requires_grad_()
    m2 = modes[det].clone().requires_grad_()
    lg2 = logits[det].clone().requires_grad_()
    ref = dev(torch.cat([m2.reshape(len(m2), -1), lg2], 1), target[det].unsqueeze(1))
    val, _ = mtp_loss(m, lg, target[det])
    assert abs(float(val) - float(ref)) < 1e-5
    val.backward()
    ref.backward()
    assert torch.allclose(m.grad, m2.grad, atol=1e-6) and torch.allclose(lg.grad, lg2.grad, atol=1e-6)


def test_devkit_target_layout_and_regression_weight() -> None:
    modes, logits, target = _batch(32, 6, 7, spread=0.1)
    dev = MTPLoss(6, regression_loss_weight=2.5, angle_threshold_degrees=8.0)
    _, rnd = _devkit_choice(dev, modes, target)
    keep = ~torch.tensor(rnd)
    ref = dev(torch.cat([modes[keep].reshape(int(keep.sum()), -1), logits[keep]], 1), target[keep][:, None])
    val, _ = mtp_loss(modes[keep], logits[keep], target[keep][:, None], regression_weight=2.5,
                      angle_threshold_deg=8.0)
    assert abs(float(val) - float(ref)) < 1e-5


def test_zero_end_point_makes_every_angle_zero_like_the_devkit() -> None:
    modes, _, _ = _batch(4, 5, 8)
    target = torch.zeros(4, T, 2)  # a standing agent
    angles = end_point_angles(modes, target)
    assert torch.all(angles == 0)
    best, qualified = best_modes(modes, target)
    assert qualified.all()
    ade = torch.linalg.vector_norm(modes - target[:, None], dim=-1).mean(-1)
    assert torch.equal(best, ade.argmin(1))


def test_fallbacks_when_no_mode_is_within_the_threshold() -> None:
    _, _, target = _batch(200, 1, 9)
    target = target[target[:, -1].norm(dim=-1) > 1]
    b = len(target)
    rot = torch.tensor([math.radians(a) for a in (40.0, -60.0, 90.0, 170.0)])
    c, s = torch.cos(rot)[None, :, None], torch.sin(rot)[None, :, None]
    x, y = target[:, None, :, 0], target[:, None, :, 1]
    scale = torch.tensor([1.0, 1.5, 0.7, 1.0])[None, :, None, None]
    modes = torch.stack([c * x - s * y, s * x + c * y], -1) * scale
    best, qualified = best_modes(modes, target, fallback="closest")
    assert not qualified.any()
    ade = torch.linalg.vector_norm(modes - target[:, None], dim=-1).mean(-1)
    assert torch.equal(best, ade.argmin(1))
    torch.manual_seed(0)
    r1, _ = best_modes(modes, target, fallback="random")
    torch.manual_seed(0)
    r2, _ = best_modes(modes, target, fallback="random")
    assert torch.equal(r1, r2), "the random fallback follows the (seeded) torch RNG"
    assert set(r1.tolist()) == {0, 1, 2, 3}, f"uniform over the modes, {b} samples"


def test_regression_options() -> None:
    modes, logits, target = _batch(16, 4, 10)
    terms = mtp_loss_terms(modes, logits, target, regression="l2")
    best = terms["best_mode"]
    sel = modes[torch.arange(16), best]
    assert torch.allclose(terms["regression"], (sel - target).norm(dim=-1).mean(-1))
    terms = mtp_loss_terms(modes, logits, target, regression="mse")
    assert torch.allclose(terms["regression"], (sel - target).pow(2).mean((1, 2)))
    cls = torch.nn.functional.cross_entropy(logits, best, reduction="none")
    assert torch.allclose(terms["loss"], cls + terms["regression"])


def _end(angle_deg: float, dist: float) -> torch.Tensor:
    """A straight target whose end point is at ``angle_deg`` from the heading (+y), ``dist`` metres away."""
    a = math.radians(angle_deg)
    end = torch.tensor([math.sin(a), math.cos(a)]) * dist
    return (torch.linspace(1 / T, 1, T)[:, None] * end)[None]


def test_described_angle_weight() -> None:
    w = lambda a, d=20.0: float(angle_weights(_end(a, d), "described"))  # noqa: E731
    assert w(0.0) == pytest.approx(1.0)
    assert w(30.0) == pytest.approx(math.exp(1.5), rel=1e-5)
    assert w(-30.0) == pytest.approx(w(30.0), rel=1e-6), "left and right turns weigh the same"
    assert 1.0 < w(10.0) < w(30.0) < w(60.0) < w(85.0), "grows with the steering angle"
    assert w(120.0) == pytest.approx(90.0), "capped at angle_max_weight"
    assert w(60.0, d=0.5) == 1.0, "a standing agent's end point has no meaningful steering angle"
    t = torch.cat([_end(a, 20.0) for a in (0.0, 45.0)])
    assert float(angle_weights(t, "described", temperature_deg=45.0)[1]) == pytest.approx(math.e, rel=1e-5)


def test_literal_angle_weight_is_the_printed_formula() -> None:
    ends = torch.cat([_end(a, 20.0) for a in (-80.0, -20.0, 0.0, 20.0, 80.0)])
    w = angle_weights(ends, "literal")
    x, y = ends[:, -1, 0], ends[:, -1, 1]
    assert torch.allclose(w, torch.exp(torch.tanh(y / x) / 20))
    assert bool(((w > math.exp(-0.05) - 1e-6) & (w < math.exp(0.05) + 1e-6)).all())
    assert float(angle_weights(torch.zeros(1, T, 2), "literal")) == 1.0, "0/0 gives weight 1"


def test_angle_scaled_loss_weights_each_sample() -> None:
    modes, logits, target = _batch(32, 5, 11)
    plain = mtp_loss_terms(modes, logits, target)["loss"]
    loss, _ = mtp_loss(modes, logits, target, angle_scaling="described")
    w = angle_weights(target, "described")
    assert float(loss) == pytest.approx(float((w * plain).mean()), rel=1e-6)
    assert float(loss) > float(plain.mean())


class _Hyp(NamedTuple):
    trajectories: torch.Tensor
    logits: torch.Tensor
    feature: torch.Tensor


def test_total_loss_with_auxiliary_branch_losses() -> None:
    modes, logits, target = _batch(8, 6, 12)
    hyps = [_Hyp(*_batch(8, 4, s)[:2], torch.zeros(8, 3)) for s in (13, 14)]
    cfg = LossConfig()
    loss, terms = total_loss((modes, logits), hyps, target, cfg)
    assert float(loss) == pytest.approx(float(mtp_loss(modes, logits, target)[0]))
    assert "aux" not in terms
    cfg = LossConfig(aux_weight=0.5, regression="l2")
    loss, terms = total_loss((modes, logits), hyps, target, cfg)
    branch = [float(mtp_loss(h.trajectories, h.logits, target, regression="l2")[0]) for h in hyps]
    expect = float(mtp_loss(modes, logits, target, regression="l2")[0]) + 0.5 * sum(branch) / 2
    assert float(loss) == pytest.approx(expect, rel=1e-6)
    assert set(terms) >= {"loss", "fused", "fused_cls", "fused_reg", "aux", "branch_0", "branch_1"}
    assert float(terms["branch_1"]) == pytest.approx(branch[1], rel=1e-6)


def test_auxiliary_regression_only_leaves_the_branch_logits_to_the_fused_term() -> None:
    modes, logits, target = _batch(8, 6, 12)
    hyps = [_Hyp(*_batch(8, 4, s)[:2], torch.zeros(8, 3)) for s in (13, 14)]
    for h in hyps:
        h.trajectories.requires_grad_()
        h.logits.requires_grad_()
    cfg = LossConfig(aux_weight=0.5, aux_classification=False, regression_weight=2.0)
    loss, terms = total_loss((modes, logits), hyps, target, cfg)
    reg = [float(mtp_loss_terms(h.trajectories, h.logits, target)["regression"].mean()) for h in hyps]
    assert float(terms["aux"]) == pytest.approx(2.0 * sum(reg) / 2, rel=1e-6)
    assert float(loss) == pytest.approx(float(terms["fused"]) + 0.5 * float(terms["aux"]), rel=1e-6)
    loss.backward()  # the fused output here does not depend on the branches: their logits get nothing
    assert all(h.logits.grad is None for h in hyps)
    assert all(float(h.trajectories.grad.abs().max()) > 0 for h in hyps)
    for h in hyps:
        h.logits.grad = None
    total_loss((modes, logits), hyps, target, LossConfig(aux_weight=0.5))[0].backward()
    assert all(float(h.logits.grad.abs().max()) > 0 for h in hyps)  # with the default, their own CE


def test_hit_target_is_the_highest_scored_mode_that_hits() -> None:
    steps = torch.arange(1, T + 1, dtype=torch.float32)
    target = torch.stack([torch.zeros(T), steps], -1).expand(3, T, 2)  # straight ahead, 1 m a step
    modes = target.unsqueeze(1).repeat(1, 4, 1, 1)
    modes[:, 0, :, 0] += 0.1  # hits, closest
    modes[:, 1, :, 0] += 1.5  # hits (1.5 m < 2 m at every point)
    modes[:, 2, -1, 0] += 2.5  # one point 2.5 m off: misses
    modes[:, 3, :, 0] += 4.0  # misses
    modes[2] += torch.tensor([10.0, 0.0])  # sample 2: nothing hits
    logits = torch.tensor([[0.0, 1.0, 5.0, 9.0], [2.0, 1.0, 5.0, 9.0], [0.0, 1.0, 5.0, 9.0]])
    best = best_modes(modes, target)[0]
    assert best.tolist() == [0, 0, 0]
    picked, hit = hit_targets(modes, logits, target, best)
    assert picked.tolist() == [1, 0, 0] and hit.tolist() == [True, True, False]
    assert hit_targets(modes, logits, target, best, radius=1.0)[0].tolist() == [0, 0, 0]
    terms = mtp_loss_terms(modes, logits, target, class_target="hit")
    assert terms["class_target"].tolist() == [1, 0, 0]
    assert torch.equal(terms["regression"], mtp_loss_terms(modes, logits, target)["regression"])  # best mode


def _fit_scores(offsets: tuple[float, float], fused_target: str) -> torch.Tensor:
    """Three fixed hypotheses - two copies of going straight, shifted sideways by ``offsets`` metres, and
    one left turn - and the ground truth straight (80 %) or left (20 %) with 0.1 m noise: 300 SGD steps
    of the fused loss on the three scores alone. Returns their softmax [3]."""
    g = torch.Generator().manual_seed(0)
    steps = torch.arange(1, T + 1, dtype=torch.float32)
    straight = torch.stack([torch.zeros(T), steps], -1)
    left = torch.stack([-0.05 * steps**2, steps], -1)
    hyps = torch.stack([straight + torch.tensor([dx, 0.0]) for dx in offsets] + [left])
    scores = torch.zeros(1, 3, requires_grad=True)
    opt = torch.optim.SGD([scores], lr=0.5)
    cfg = LossConfig(fused_target=fused_target)
    for _ in range(300):
        which = torch.rand(64, generator=g) < 0.8
        target = torch.where(which[:, None, None], straight, left) + 0.1 * torch.randn(64, T, 2, generator=g)
        loss, _ = total_loss((hyps.expand(64, 3, T, 2), scores.expand(64, 3)), None, target, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
    return torch.softmax(scores.detach()[0], 0)


@pytest.mark.parametrize("fused_target", ["best", "hit"])
def test_hit_target_keeps_one_copy_of_each_future_in_the_top_k(fused_target: str) -> None:
    """Two near-identical hypotheses A, A' of the likely future (80 %) and one B of the other (20 %), the
    ground truth between A and A': trained against the best mode, A and A' share the 80 % and are the top
    2, so B's samples are missed; against the highest-scored hit, one copy takes the 80 % and the top 2
    are A and B (the duplicate problem of the select fusion, docs/model.md point 10)."""
    p = _fit_scores((0.2, -0.2), fused_target)
    top2 = set(p.topk(2).indices.tolist())
    if fused_target == "best":
        assert top2 == {0, 1}
    else:
        assert 2 in top2 and len(top2 & {0, 1}) == 1
        assert float(p[2]) == pytest.approx(0.2, abs=0.05)


def test_soft_target_is_a_distribution_over_modes_by_ade() -> None:
    steps = torch.arange(1, T + 1, dtype=torch.float32)
    target = torch.stack([torch.zeros(T), steps], -1).expand(2, T, 2)
    modes = target.unsqueeze(1).repeat(1, 3, 1, 1)
    modes[:, 0, :, 0] += 0.5  # ADE 0.5 m
    modes[:, 1, :, 0] -= 0.5  # ADE 0.5 m: a near-duplicate of mode 0 on the other side
    modes[:, 2, :, 0] += 3.0  # ADE 3 m
    q = soft_targets(modes, target, temperature=1.0)
    assert torch.allclose(q.sum(1), torch.ones(2))
    assert float(q[0, 0]) == pytest.approx(float(q[0, 1]))
    assert float(q[0, 2] / q[0, 0]) == pytest.approx(math.exp(-2.5))
    assert float(soft_targets(modes, target, temperature=0.05)[0, 2]) < 1e-20  # cold: only the closest
    logits = torch.tensor([[0.0, 1.0, 2.0], [2.0, 0.0, 0.0]], requires_grad=True)
    terms = mtp_loss_terms(modes, logits, target, class_target="soft")
    expect = -(q * torch.log_softmax(logits, 1)).sum(1)
    assert torch.allclose(terms["classification"], expect, atol=1e-6)
    assert torch.equal(terms["regression"], mtp_loss_terms(modes, logits, target)["regression"])  # best mode
    terms["loss"].sum().backward()
    assert logits.grad is not None and float(logits.grad[0, 2]) > 0  # the far mode is pushed down


@pytest.mark.parametrize("fused_target", ["best", "soft"])
def test_soft_target_keeps_duplicates_together_and_the_other_future_its_mass(fused_target: str) -> None:
    """Against the best mode, which of two near-duplicates wins depends on the ground truth's noise, so
    their split of the 80 % follows the noise; the soft target gives each of them half of it on every
    sample, and the other future keeps its 20 % either way."""
    p = _fit_scores((0.3, -0.1), fused_target)
    assert float(p[2]) == pytest.approx(0.2, abs=0.05)
    if fused_target == "best":  # the copy 0.1 m off the mean future takes nearly all of the 80 %
        assert float(p[1]) > 0.7 and float(p[0]) < 0.1
    else:  # ADE 0.3 vs 0.1 m at 1 m temperature: exp(0.2) = 1.22 times the weight, not all of it
        assert float(p[1] / p[0]) == pytest.approx(math.exp(0.2), rel=0.1)


def test_bad_input_is_named() -> None:
    modes, logits, target = _batch(4, 3, 15)
    with pytest.raises(ValueError, match="logits must be"):
        mtp_loss(modes, logits[:, :2], target)
    with pytest.raises(ValueError, match="target must be"):
        mtp_loss(modes, logits, target[:, :6])
    with pytest.raises(ValueError, match="regression="):
        mtp_loss(modes, logits, target, regression="huber")
    with pytest.raises(ValueError, match="fallback"):
        mtp_loss(modes, logits, target, fallback="first")
    with pytest.raises(ValueError, match="angle_scaling"):
        LossConfig(angle_scaling="tanh").validate()
    with pytest.raises(ValueError, match="fused_target"):
        LossConfig(fused_target="closest").validate()
    with pytest.raises(ValueError, match="hit_radius"):
        LossConfig(hit_radius=0).validate()
    with pytest.raises(ValueError, match="soft_temperature"):
        LossConfig(fused_target="soft", soft_temperature=0.0).validate()
    with pytest.raises(ValueError, match="class_target"):
        mtp_loss_terms(modes, logits, target, class_target="closest")
