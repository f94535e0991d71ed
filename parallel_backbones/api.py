"""The public API: any fan-in model on one process or many, ``pb.distribute``.

    import parallel_backbones as pb
    engine = pb.distribute(model, loss_fn, placement="auto", micro_batches=1)
    opt = torch.optim.SGD(engine.parameters(), lr=0.1)
    loss = engine.train_step(batch); engine.clip_grad_norm(1.0); opt.step(); opt.zero_grad()
    pred = engine.predict(batch)           # on the fusion rank of each dp column, None elsewhere
    state = engine.full_state_dict()       # model.state_dict() as one process holds it, on rank 0

``model`` is an ``nn.Module`` with ``.branches`` (``nn.ModuleList``), ``.branch_inputs(batch) -> list``
(branch ``i``'s input: a tensor, a tuple (called as ``branch(*x)``) or a dict (``branch(**x)``); ``None``
for a branch whose input this rank does not hold) and ``.fuse(outputs, batch) -> prediction``;
``loss_fn(prediction, batch)`` returns the batch-mean loss (or ``(loss, {name: tensor})``). The process
group is the caller's when initialised, torchrun's environment's when not, none for one process. The full
contract, placement rule and refusals: ``docs/runner.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from parallel_backbones.batch import batch_rows, split_rows
from parallel_backbones.cost_placement import assign_rows, measure_costs, row_loads
from parallel_backbones.fanin import FanIn, FanInError, check_model
from parallel_backbones.placement import Placement, PlacementError

PlacementSpec = str | Sequence[Sequence[int]]


def _world(device: torch.device | str | None, timeout_s: float) -> tuple[int, int, torch.device]:
    """(rank, world size, device): the caller's process group, else torchrun's environment, else one
    process."""
    if not dist.is_initialized() and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        from parallel_backbones.distributed import init_distributed

        env = init_distributed(timeout_s, device=str(device) if device is not None else None)
        return env.rank, env.world_size, env.device
    if device is None:
        backend = dist.get_backend() if dist.is_initialized() else ""
        cuda = torch.cuda.is_available() and backend != "gloo"
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = f"cuda:{local % torch.cuda.device_count()}" if cuda else "cpu"
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), torch.device(device)
    return 0, 1, torch.device(device)


def _geometry(n: int, world: int, placement: PlacementSpec, dp: int | None, dedicated: bool) -> Placement:
    """The layout's geometry (and its rows, for an explicit list); ``PlacementError`` when it does not fit."""
    if isinstance(placement, str):
        if placement not in ("auto", "index"):
            raise PlacementError(f"placement={placement!r}: give 'auto', 'index' or a list of branch lists "
                                 "such as [[0], [1, 2]]")
        return Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
    rows = tuple(tuple(int(i) for i in row) for row in placement)
    extra = 1 if dedicated else 0
    mesh_rows = len(rows) + extra
    if dp is None:
        dp = world // mesh_rows if mesh_rows and world % mesh_rows == 0 else 0
    if not rows or dp < 1 or mesh_rows * dp != world:
        try:
            fit = Placement.from_world(n, world, dedicated_fusion=dedicated)
            hint = f"with {world} ranks give {fit.branch_degree} rows (x dp {fit.dp})"
        except PlacementError as e:
            hint = str(e).replace("\n", " ")
        raise PlacementError(f"placement {[list(r) for r in rows]} needs a multiple of {mesh_rows} ranks, "
                             f"not {world}: {hint}")
    return Placement(n, len(rows), dp, dedicated, rows=rows)


class DistributedModel:
    """A fan-in model placed on this job's ranks (what :func:`distribute` returns).

    Every method is called by every rank in the same order (several are collectives). ``layout`` is per
    global rank the branch indices it holds (``None`` until an ``auto`` placement has seen its first
    batch); ``dp_size`` / ``dp_rank``: the data-parallel degree and this rank's column (give each column its
    own shard of the data, every rank of a column the same batch: :meth:`column`).
    """

    def __init__(self, model: nn.Module, loss_fn: Callable[[Any, Any], Any] | None, geometry: Placement,
                 auto: bool, rank: int, device: torch.device, micro_batches: int,
                 autocast: Callable[[], contextlib.AbstractContextManager[Any]], compile_mode: str | None,
                 verbose: bool) -> None:
        self.model, self.loss_fn, self.geometry, self.auto = model, loss_fn, geometry, auto
        self.rank, self.device, self.micro_batches = rank, device, micro_batches
        self.autocast, self.compile_mode, self.verbose = autocast, compile_mode, verbose
        self.world_size = geometry.world_size
        self.dp_size = geometry.dp
        self.dp_rank = rank % geometry.dp
        self.costs: tuple[list[float], float] | None = None  # measured seconds (auto placement)
        self.placement: Placement | None = None
        self.terms: dict[str, float] = {}
        self._core: FanIn | None = None
        self._mesh = geometry.build_mesh(device.type) if dist.is_initialized() else None
        self._training = True

    # ------------------------------------------------------------------ placing
    def _place(self, batch: Any | None) -> FanIn:
        if self._core is not None:
            return self._core
        placement = self.geometry
        if self.auto and placement.branch_degree > 1:  # which branches share a row is a choice
            placement = self._by_cost(batch)
        self.placement = placement
        role = placement.role_from_mesh(self._mesh) if self._mesh is not None else placement.role(0, 0)
        dp_group = self._mesh["dp"].get_group() if self._mesh is not None and placement.dp > 1 else None
        self._core = FanIn(self.model, self.loss_fn, placement, role, self.device, self.micro_batches,
                           dp_group, self.autocast, self.compile_mode).train(self._training)
        if self.verbose and self.rank == 0:
            print(self.describe(), flush=True)
        return self._core

    def _by_cost(self, batch: Any | None) -> Placement:
        """Rank 0 measures every branch and the fusion on its column's ``batch`` and chooses the rows;
        every rank gets the same answer (a broadcast), or the same error."""
        if batch is None:
            raise FanInError("placement='auto' measures the branches on a batch: call train_step or predict "
                             "first, or give distribute(..., example_batch=batch)")
        g = self.geometry
        box: list[Any] = [None]
        if self.rank == 0:
            try:
                costs, fusion = measure_costs(self.model, batch, self.loss_fn, self.device)
                box[0] = (costs, fusion, assign_rows(costs, fusion, g.branch_degree, g.dedicated_fusion))
            except Exception as e:  # noqa: BLE001 - every rank raises it, so no peer waits
                box[0] = f"placement='auto' could not measure the branches: {type(e).__name__}: {e}"
        if dist.is_initialized():
            dist.broadcast_object_list(box, src=0)
        if isinstance(box[0], str):
            raise FanInError(" ".join(box[0].split()))
        costs, fusion, rows = box[0]
        self.costs = (costs, fusion)
        return dataclasses.replace(g, rows=tuple(rows))

    def describe(self) -> str:
        """The placement on one line (with the measured costs and the slowest rank's load for ``auto``)."""
        p = self.placement or self.geometry
        text = f"parallel_backbones: {p.describe()}"
        if self.costs is not None:
            costs, fusion = self.costs
            ms = ", ".join(f"{i}: {1e3 * c:.2f}" for i, c in enumerate(costs))
            rows = [p.branches_of_row(r) for r in range(1 if p.dedicated_fusion else 0, p.mesh_rows)]
            index = Placement.index_rows(p.num_branches, p.branch_degree)
            worst = max(row_loads(rows, costs, fusion, p.dedicated_fusion))
            worst_index = max(row_loads(index, costs, fusion, p.dedicated_fusion))
            text += (f"; placed by measured cost (forward+backward ms, branch {ms}; fusion "
                     f"{1e3 * fusion:.2f}): slowest rank {1e3 * worst:.2f} ms "
                     f"(by index {1e3 * worst_index:.2f} ms)")
        return text

    # ------------------------------------------------------------------ the API
    @property
    def layout(self) -> list[list[int]] | None:
        """Per global rank, the branch indices it holds (``None`` before an ``auto`` placement is made)."""
        p = self.placement
        if p is None:
            return None
        return [list(p.branches_of_row(p.coords_of(r)[0])) for r in range(p.world_size)]

    @property
    def is_writer(self) -> bool:
        return self.rank == 0

    def train_step(self, batch: Any, global_batch: int | None = None) -> float:
        """Forward + backward of this dp column's batch; -> the global batch's mean loss on every rank
        (``terms`` holds every term of ``loss_fn`` on the fusion ranks)."""
        self.terms = self._place(batch).step(batch, global_batch)
        return self.terms["loss"]

    def predict(self, batch: Any) -> Any:
        """No-gradient prediction of this column's batch on its fusion rank, ``None`` elsewhere."""
        res = self._place(batch).predict(batch)
        return None if res is None else res[0]

    def clip_grad_norm(self, max_norm: float) -> None:
        """``torch.nn.utils.clip_grad_norm_`` over the whole model, every parameter counted once."""
        if self._core is not None:  # before the first step no parameter has a gradient
            self._core.clip_grad_norm(max_norm)

    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """This rank's parameters under the model's names (before an ``auto`` placement: every one)."""
        if self._core is None:
            return ((n, p) for n, p in self.model.named_parameters() if p.requires_grad)
        return self._core.named_parameters()

    def parameters(self) -> list[nn.Parameter]:
        """This rank's share of the parameters (what its optimizer steps). Before an ``auto`` placement
        has seen a batch: every parameter (those placed elsewhere never get a gradient, which torch's
        optimizers skip); give ``example_batch`` to ``distribute`` to get the share at once."""
        return [p for _, p in self.named_parameters()]

    def full_state_dict(self) -> dict[str, Tensor] | None:
        """``model.state_dict()`` as one process holds it, on rank 0 (``None`` elsewhere; collective)."""
        if self._core is None:
            return {k: v.detach().cpu() for k, v in self.model.state_dict().items()} if self.rank == 0 \
                else None
        res = self._core.checkpoint_state(None)
        return None if res is None else res[0]

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        """A one-process ``state_dict`` (any layout's :meth:`full_state_dict`) into this rank's model."""
        self.model.load_state_dict(state)

    def column(self, batch: Any) -> Any:
        """This rank's dp column's share of a global batch (``torch.tensor_split`` of its batch-first
        tensors): what each column's ranks give :meth:`train_step`."""
        return split_rows(batch, self.dp_size, batch_rows(batch))[self.dp_rank] if self.dp_size > 1 else batch

    def train(self, mode: bool = True) -> DistributedModel:
        self._training = mode
        self.model.train(mode)
        if self._core is not None:
            self._core.train(mode)
        return self

    def eval(self) -> DistributedModel:
        return self.train(False)


def distribute(model: nn.Module, loss_fn: Callable[[Any, Any], Any] | None, placement: PlacementSpec = "auto",
               micro_batches: int = 1, *, dp: int | None = None, dedicated_fusion: bool = False,
               device: torch.device | str | None = None, autocast: torch.dtype | None = None,
               compile_mode: str | None = None, example_batch: Any = None, timeout_s: float = 300.0,
               verbose: bool = True) -> DistributedModel:
    """Place ``model``'s branches on this job's ranks (see the module docstring).

    ``placement``: ``"auto"`` (by measured cost, on ``example_batch`` or the first batch), ``"index"``
    (contiguous blocks by index) or the rows by hand (``[[0], [1, 2]]``: row 0 runs the fusion too);
    ``dp``: data-parallel columns (default: what the world size gives); ``dedicated_fusion``: the fusion on
    a rank of its own; ``autocast``: a dtype (``torch.bfloat16``) for the training forwards;
    ``compile_mode``: ``torch.compile`` each rank's stages.

    :raises FanInError: a model without the contract; ``PlacementError``: a placement that does not fit the
        world size (listing the layouts that do)."""
    n = check_model(model)
    if micro_batches < 1:
        raise FanInError(f"micro_batches must be >= 1, got {micro_batches}")
    rank, world, dev = _world(device, timeout_s)
    geometry = _geometry(n, world, placement, dp, dedicated_fusion)
    auto_cast: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext
    if autocast is not None:
        def auto_cast() -> contextlib.AbstractContextManager[Any]:
            return torch.autocast(dev.type, dtype=autocast)
    engine = DistributedModel(model, loss_fn, geometry, placement == "auto", rank, dev, micro_batches,
                              auto_cast, compile_mode, verbose)
    if placement != "auto" or example_batch is not None:
        engine._place(example_batch)  # noqa: SLF001 - its own module
    return engine


__all__ = ["DistributedModel", "FanInError", "PlacementError", "distribute"]
