"""References for the real-model runner tests, built without the runner, and the comparisons that see
what training changed.

    ref = plain_loop(cfg, train_set, val_set, dp=1, micro_batches=2)   # a plain loop, no engine, no trainer
    assert_updates_match(run_state, ref, names)                         # per branch and for the fusion

``plain_loop`` is the model and its loss in a loop: the run's seed, model and batches (``epoch_batches``,
the data loader), each batch cut the way dp columns x micro-batches cut it, each piece's loss weighted by
its share of the batch, clipping (``clip_grad_norm_``'s rule), the ``[optim]`` SGD at the scheduled rate,
and after each epoch the validation the trainer runs. It records each step's gradient norm before clipping.

The comparisons look at updates (end minus start of each parameter group: every branch, the fusion), not
at end points: a lost or halved gradient of one group changes its update by tens of percent while
float32 reordering changes it by about 1e-5 of the update.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from torch import Tensor

from data.dataset import epoch_batches, make_loader
from launch.config import RunConfig
from launch.training.build import model_for_data, seed_everything
from launch.training.predict import validate
from parallel_backbones.engine import LocalEngine, ModelLoss, model_output

UPDATE_RTOL = 2e-3  # |run update - reference update| / |reference update|, each parameter group


class Reference(NamedTuple):
    init: dict[str, Tensor]  # every parameter at initialisation
    state: dict[str, Tensor]  # the state_dict at the end
    losses: list[tuple[str, int, float]]  # (kind, step, loss) of each train and val record
    grad_norms: list[float]  # each step's gradient norm before clipping


def _pieces(batch: dict[str, Any], dp: int, micro_batches: int) -> list[tuple[Tensor, Tensor, Tensor]]:
    """The batch cut as dp columns (``tensor_split``) each cut into micro-batches (``tensor_split``)."""
    out = []
    for cols in zip(*(torch.tensor_split(batch[k], dp) for k in ("images", "state", "target")), strict=True):
        out += list(zip(*(torch.tensor_split(t, micro_batches) for t in cols), strict=True))
    return out


def _clip(model: torch.nn.Module, max_norm: float) -> float:
    """``clip_grad_norm_``'s rule (coefficient ``max_norm / (norm + 1e-6)`` when below 1) with the squares
    summed in float64, as the project documents it; -> the norm before clipping. A float32 norm differs in
    the 7th digit, and the loss's best-mode choice (an argmin) turns that into other steps later."""
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    norm = float(sum(g.double().pow(2).sum() for g in grads).sqrt())
    if max_norm > 0 and max_norm / (norm + 1e-6) < 1:
        for g in grads:
            g.mul_(max_norm / (norm + 1e-6))
    return norm


def plain_loop(cfg: RunConfig, train_set: Any, val_set: Any, dp: int = 1, micro_batches: int = 1,
               epochs: int | None = None) -> Reference:
    """The run ``cfg`` trains, as a plain loop over the model and its loss in this process (one thread)."""
    torch.set_num_threads(1)
    t, o = cfg.train, cfg.optim
    seed_everything(t.seed)
    model = model_for_data(cfg, train_set)
    init = {n: p.detach().clone() for n, p in model.named_parameters()}
    loss_fn = ModelLoss.of(model, cfg.loss)
    assert o.name == "sgd", "the references compare SGD runs (linear in the gradients)"
    opt = torch.optim.SGD(model.parameters(), lr=o.lr, momentum=o.momentum, weight_decay=o.weight_decay)
    n_batches = len(epoch_batches(len(train_set), t.batch_size, t.seed, 0))
    losses: list[tuple[str, int, float]] = []
    norms: list[float] = []
    step = 0
    for epoch in range(epochs or t.epochs):
        batches = epoch_batches(len(train_set), t.batch_size, t.seed, epoch)
        model.train()
        for rows, batch in zip(batches, make_loader(train_set, batches, 0, 0), strict=True):
            for group in opt.param_groups:
                group["lr"] = o.lr_at(step, t.epochs * n_batches)
            opt.zero_grad(set_to_none=True)
            total = 0.0
            for img, st, tgt in _pieces(batch, dp, micro_batches):
                loss, _ = loss_fn(model_output(model, img, st), tgt)
                (loss * img.shape[0] / len(rows)).backward()
                total += float(loss.detach()) * img.shape[0] / len(rows)
            norms.append(_clip(model, o.grad_clip))
            opt.step()
            step += 1
            losses.append(("train", step, total))
        engine = LocalEngine(model, loss_fn, torch.device("cpu"))
        metrics = validate(engine, val_set, ModelLoss.for_validation(model, cfg.loss),
                           t.eval_batch_size or t.batch_size, 0)
        losses.append(("val", step, metrics["val_loss"]))
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return Reference(init, state, losses, norms)


def groups(names: list[str] | set[str]) -> dict[str, list[str]]:
    """Parameter names by group: ``branches.<i>`` for each branch, ``fusion``."""
    out: dict[str, list[str]] = {}
    for name in sorted(names):
        key = ".".join(name.split(".")[:2]) if name.startswith("branches.") else name.split(".")[0]
        out.setdefault(key, []).append(name)
    return out


def update_errors(got: dict[str, Tensor], ref: Reference) -> dict[str, tuple[float, float]]:
    """For each parameter group: (|got - init - ref update| / |ref update|, |ref update| / |init|)."""
    out = {}
    for group, names in groups(list(ref.init)).items():
        want = torch.cat([(ref.state[n] - ref.init[n]).flatten().double() for n in names])
        have = torch.cat([(got[n] - ref.init[n]).flatten().double() for n in names])
        size = torch.cat([ref.init[n].flatten().double() for n in names]).norm()
        out[group] = (float((have - want).norm() / want.norm()), float(want.norm() / size))
    return out


def assert_updates_match(got: dict[str, Tensor], ref: Reference, label: str = "",
                         rtol: float = UPDATE_RTOL) -> None:
    """Every parameter group (each branch, the fusion) of ``got`` moved as the reference moved it."""
    assert set(ref.init) <= set(got), label
    errors = update_errors(got, ref)
    assert {g for g in errors if g.startswith("branches.")} and "fusion" in errors, label
    bad = {g: e for g, e in errors.items() if e[0] > rtol}
    assert not bad, f"{label}: parameter groups whose update differs (relative error, update/size): {bad}"


def assert_losses_match(got: list[tuple[str, int, float]], ref: Reference, label: str = "",
                        rel: float = 1e-5) -> None:
    """The same train and val records, step for step, each loss to ``rel``."""
    assert [x[:2] for x in got] == [x[:2] for x in ref.losses], label
    for a, b in zip(got, ref.losses, strict=True):
        assert abs(a[2] - b[2]) <= rel * abs(b[2]), (label, a, b)
