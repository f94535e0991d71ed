"""The branch-parallel fan-in step of any model with ``.branches``, ``.branch_inputs(batch)`` and
``.fuse(outputs, batch)``: one rank's part (``pb.distribute`` builds it; ``runner.FanInEngine`` is
ParallelNet's face of it).

For every micro-batch of a dp column's batch a branch rank runs its branches on their inputs, packs the
outputs into one contiguous tensor (``parallel_backbones.wire``), ``isend`` s a detached copy to the
fusion rank, later ``recv`` s its gradient and calls ``torch.autograd.backward``; the fusion rank pre-posts
every ``irecv``, runs its own branches, cuts their outputs out of the graph, runs ``fuse`` and the loss,
backpropagates through the fusion only, ships each remote gradient, and only then runs its own branches'
backward. Correct by the order of messages alone (NCCL ignores tags). With ``dp > 1`` each stage is a DDP
module over the mesh's ``dp`` group (each replica keeps its own BatchNorm statistics); micro-batches
accumulate under ``no_sync``. Before the first step every rank learns each branch's output structure (a
two-sample eval-mode probe of its own branches, gathered once) and the column's batch sizes are checked.
Without a process group (one process) the same code runs every branch and the fusion here.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from parallel_backbones.batch import batch_rows, call_branch, cat_rows, split_rows, take_rows, to_device
from parallel_backbones.checkpoint_gather import gather_checkpoint_state
from parallel_backbones.engine import clip_grads, load_engine_state
from parallel_backbones.placement import Placement, RankRole
from parallel_backbones.wire import Layout, Link, OutputError, pack, unpack, wire_dtype

LossFn = Callable[[Any, Any], Any]  # loss_fn(prediction, batch) -> scalar | (scalar, {name: tensor})


class FanInError(ValueError):
    """A model, batch or output the fan-in cannot run; one line naming the fix."""


class _BranchStage(nn.Module):
    """The branches one rank holds; ``forward(inputs: list) -> list`` (input ``j`` to branch ``j``)."""

    def __init__(self, branches: Sequence[nn.Module]) -> None:
        super().__init__()
        self.branches = nn.ModuleList(branches)

    def forward(self, inputs: list[Any]) -> list[Any]:
        return [call_branch(branch, x) for branch, x in zip(self.branches, inputs, strict=True)]


class _FusionStage(nn.Module):
    """Every part of the model outside ``.branches`` (its own module, for DDP), calling ``fuse``."""

    def __init__(self, model: nn.Module, fuse: Callable[[list[Any], Any], Any]) -> None:
        super().__init__()
        self.parts = nn.ModuleDict({n: m for n, m in model.named_children() if n != "branches"})
        self.own = nn.ParameterList(list(model.parameters(recurse=False)))
        object.__setattr__(self, "_fuse", fuse)  # not a submodule: keeps the branches' parameters out

    def forward(self, outputs: list[Any], batch: Any) -> Any:
        return self._fuse(outputs, batch)


def check_model(model: Any) -> int:
    """-> the number of branches; :class:`FanInError` unless ``model`` is an ``nn.Module`` with a non-empty
    ``branches`` ``nn.ModuleList``, a ``branch_inputs`` and a ``fuse``."""
    name = type(model).__name__
    if not isinstance(model, nn.Module):
        raise FanInError(f"the model must be a torch.nn.Module, got {name}")
    branches = getattr(model, "branches", None)
    if not isinstance(branches, nn.ModuleList) or len(branches) == 0:
        raise FanInError(f"{name} has no branches: give it `self.branches = nn.ModuleList([...])`, one "
                         "module per branch (every other parameter belongs to the fusion)")
    for attr, sig in (("branch_inputs", "branch_inputs(batch) -> list"), ("fuse", "fuse(outputs, batch)")):
        if not callable(getattr(model, attr, None)):
            raise FanInError(f"{name} has no {attr}: define `{sig}` (see docs/runner.md)")
    return len(branches)


def _ddp(module: nn.Module, group: Any, device: torch.device) -> nn.Module:
    from torch.nn.parallel import DistributedDataParallel as DDP

    # replicas keep their own BatchNorm statistics: no buffer sync before each forward (torch >= 2.14
    # names it forward_sync_buffers); no device_ids: inputs stay where the caller put them
    params = inspect.signature(DDP.__init__).parameters
    no_sync = {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {
        "broadcast_buffers": False}
    return DDP(module, process_group=group, device_ids=None, **no_sync)


class FanIn:
    """One rank's part of a fan-in model placed by ``placement``.

    Every rank holds the *whole* model, built with the same seed; the engine moves the parts its
    ``role`` needs to ``device``. ``branch_inputs`` / ``fuse`` default to the model's own methods;
    ``loss_fn(prediction, batch)`` returns a scalar (the batch mean) or ``(scalar, {name: tensor})``.
    ``autocast`` wraps the stages' training forwards; ``compile_mode`` compiles the stages.
    """

    def __init__(self, model: nn.Module, loss_fn: LossFn | None, placement: Placement, role: RankRole,
                 device: torch.device, micro_batches: int = 1, dp_group: Any = None,
                 autocast: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext,
                 compile_mode: str | None = None, branch_inputs: Callable[[Any], Any] | None = None,
                 fuse: Callable[[list[Any], Any], Any] | None = None) -> None:
        if micro_batches < 1:
            raise ValueError(f"micro_batches must be >= 1, got {micro_batches}")
        if len(model.branches) != placement.num_branches:
            raise ValueError(f"model has {len(model.branches)} branches, placement {placement.num_branches}")
        self.model, self.loss_fn, self.placement, self.role = model, loss_fn, placement, role
        self.device, self.micro_batches, self.dp_group = device, micro_batches, dp_group
        self.autocast = autocast
        self.branch_inputs = branch_inputs or model.branch_inputs
        self.fuse = fuse or model.fuse
        self.distributed = dist.is_initialized()
        staged = device.type == "cuda" and self.distributed and dist.get_backend() == "gloo"
        self.link = Link(device, staged=staged)
        self.is_writer = role.is_writer
        self.min_batch = placement.dp  # every dp column needs a sample
        self.names = {id(p): n for n, p in model.named_parameters()}
        self.stage: nn.Module | None = None
        self.fusion: nn.Module | None = None
        if role.branches:
            self.stage = _BranchStage([model.branches[i] for i in role.branches]).to(device)
        if role.is_fusion:
            self.fusion = _FusionStage(model, self.fuse).to(device)
        self.ddp = placement.dp > 1
        if self.ddp:
            if dp_group is None:
                raise ValueError("placement.dp > 1 needs the mesh's dp process group")
            self.stage = _ddp(self.stage, dp_group, device) if self.stage is not None else None
            self.fusion = _ddp(self.fusion, dp_group, device) if self.fusion is not None else None
        if compile_mode is not None:
            for mod in (self.stage, self.fusion):
                if mod is not None:
                    mod.compile(mode=None if compile_mode == "default" else compile_mode)
        self.layouts: list[Layout | None] | None = None  # every branch's output (this column), once known

    # ------------------------------------------------------------------ parameters and modes
    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """This rank's trainable parameters under the whole model's names."""
        seen: set[int] = set()
        for mod in (self.stage, self.fusion):
            for p in mod.parameters() if mod is not None else ():
                if id(p) not in seen and p.requires_grad:
                    seen.add(id(p))
                    yield self.names[id(p)], p

    def parameters(self) -> list[nn.Parameter]:
        return [p for _, p in self.named_parameters()]

    def train(self, mode: bool = True) -> FanIn:
        for mod in (self.stage, self.fusion):
            if mod is not None:
                mod.train(mode)
        return self

    def eval(self) -> FanIn:
        return self.train(False)

    # ------------------------------------------------------------------ what every rank agrees on
    def _inputs(self, batch: Any) -> list[Any]:
        """This rank's branches' inputs from ``branch_inputs(batch)`` (checked)."""
        n = self.placement.num_branches
        every = self.branch_inputs(batch)
        if not isinstance(every, list | tuple) or len(every) != n:
            got = f"{len(every)} inputs" if isinstance(every, list | tuple) else type(every).__name__
            raise FanInError(f"branch_inputs(batch) returned {got} for {n} branches; return a list with one "
                             "input per branch (None for a branch whose input this rank does not hold)")
        mine = [every[i] for i in self.role.branches]
        missing = [i for i, x in zip(self.role.branches, mine, strict=True) if x is None]
        if missing:
            raise FanInError(f"branch_inputs(batch) gave no input for branch(es) {missing}, which this rank "
                             "holds; give every held branch its input")
        return mine

    def _probe(self, inputs: list[Any], rows: int) -> dict[int, Layout]:
        """The output layout of each of this rank's branches (an eval-mode forward of two samples)."""
        n, layouts = min(2, rows), {}
        devices = [self.device] if self.device.type == "cuda" else []
        with torch.no_grad(), torch.random.fork_rng(devices=devices):
            for i, x in zip(self.role.branches, inputs, strict=True):
                branch = self.model.branches[i]
                was = branch.training
                branch.eval()
                try:
                    out = call_branch(branch, to_device(take_rows(x, n, rows), self.device))
                finally:
                    branch.train(was)
                layouts[i] = Layout.of(out, n, i)
        return layouts

    def _agree(self, batch: Any, rows: int) -> None:
        """Once: every branch's output layout and the column's batch sizes, known to every rank (one
        ``all_gather_object``); an error on any rank is raised on all of them."""
        if self.layouts is not None:
            return
        mine: dict[int, Layout] = {}
        error = ""
        try:
            inputs = self._inputs(batch)
            mine = self._probe(inputs, rows) if self.role.branches else {}
        except (FanInError, OutputError) as e:
            error = str(e)
        except Exception as e:  # noqa: BLE001 - raised on every rank, so no peer waits for this one
            error = f"rank {self.role.rank}: {type(e).__name__}: {' '.join(str(e).split())}"
        info = (self.role.dp_coord, rows, mine, error)
        every = [info]
        if self.distributed:
            every = [None] * dist.get_world_size()
            dist.all_gather_object(every, info)
        errors = [e for *_, e in every if e]
        if errors:
            raise FanInError(errors[0])
        sizes = sorted({(c, b) for c, b, _, _ in every if c == self.role.dp_coord})
        if len(sizes) > 1:
            raise FanInError(f"the ranks of dp column {self.role.dp_coord} got batches of different sizes "
                             f"{[b for _, b in sizes]}; give every rank of a column the same batch "
                             "(shard the data by engine.dp_rank only)")
        merged = {i: lay for c, _, m, _ in every if c == self.role.dp_coord for i, lay in m.items()}
        self.layouts = [merged.get(i) for i in range(self.placement.num_branches)]

    def _row_layouts(self, row: int) -> list[Layout]:
        assert self.layouts is not None
        return [self.layouts[i] for i in self.placement.branches_of_row(row)]  # type: ignore[misc]

    def _row_shape(self, row: int, rows: int) -> tuple[tuple[int, int], torch.dtype]:
        lays = self._row_layouts(row)
        return (rows, sum(lay.width for lay in lays)), wire_dtype(lays)

    # ------------------------------------------------------------------ training
    def _sync_ctx(self, module: nn.Module | None, last: bool) -> contextlib.AbstractContextManager:
        if self.ddp and module is not None and not last:
            return module.no_sync()
        return contextlib.nullcontext()

    def step(self, batch: Any, global_batch: int | None = None) -> dict[str, float]:
        """Forward and backward of one dp column batch; gradients land in ``.grad`` (no optimizer step).

        ``global_batch``: samples over all dp columns (default ``rows * dp``); each micro-batch's loss is
        weighted ``B_i * dp / global_batch`` so the DDP average is the global-batch mean. -> the global
        mean ``{"loss": ...}`` on every rank (a collective), every other term on the fusion ranks."""
        rows = batch_rows(batch)
        total = global_batch or rows * self.placement.dp
        self._agree(batch, rows)
        micro = split_rows(batch, self.micro_batches, rows)
        inputs = [self._inputs(mb) for mb in micro] if self.stage is not None else []
        terms = None
        if self.role.is_fusion:
            terms = self._fusion_train(micro, inputs, total)
        else:
            self._branch_train(inputs)
        return self._reduce_terms(terms, rows)

    def _reduce_terms(self, terms: dict[str, Tensor] | None, rows: int) -> dict[str, float]:
        """Sum the loss over every rank (the other terms over the fusion ranks' dp group), then read it
        all to the host at once."""
        dev, f64 = self.link.reduce_device, torch.float64
        if terms is None:  # a branch rank: it only takes part in the sum
            stats = torch.zeros(2, device=dev, dtype=f64)
        else:
            count = torch.tensor(rows, device=dev, dtype=f64)
            stats = torch.stack([terms["loss"].to(dev, f64) * rows, count])
        stats = self.link.all_reduce(stats)
        keys = [k for k in (terms or {}) if k != "loss"]
        if terms is None or not keys:
            return {"loss": float(stats[0] / stats[1])}
        vec = torch.stack([terms[k].to(dev, f64) for k in keys])
        if self.placement.dp > 1:  # the fusion ranks of all columns: mean of every term over the columns
            summed = self.link.all_reduce(torch.cat([vec * rows, vec.new_tensor([rows])]), self.dp_group)
            vec = summed[:-1] / summed[-1]
        values = torch.cat([stats, vec]).tolist()
        return {"loss": values[0] / values[1], **dict(zip(keys, values[2:], strict=True))}

    def _forward_packed(self, inputs: list[Any], last: bool) -> Tensor:
        assert self.stage is not None
        with self._sync_ctx(self.stage, last), self.autocast():
            outs = self.stage(to_device(inputs, self.device))
        return pack(outs, self._row_layouts(self.role.branch_coord))

    def _branch_train(self, inputs: list[list[Any]]) -> None:
        fusion_rank = self.role.fusion_rank
        outs, sends = [], []
        for i, x in enumerate(inputs):
            packed = self._forward_packed(x, last=i == len(inputs) - 1)
            sends.append(self.link.isend(packed.detach().contiguous(), dst=fusion_rank))
            outs.append(packed)
        if self.ddp:  # one backward: one DDP all-reduce, overlapped with the backward
            grads = [self.link.recv(p.shape, src=fusion_rank, dtype=p.dtype) for p in outs]
            torch.autograd.backward(outs, grads)
        else:  # backward of micro-batch i while the fusion rank still works on i+1
            for p in outs:
                torch.autograd.backward(p, self.link.recv(p.shape, src=fusion_rank, dtype=p.dtype))
        for req in sends:
            req.wait()

    def _loss(self, prediction: Any, batch: Any) -> tuple[Tensor, dict[str, Tensor]]:
        if self.loss_fn is None:
            raise FanInError("this engine has no loss function: give loss_fn to train")
        res = self.loss_fn(prediction, batch)
        loss, terms = res if isinstance(res, tuple) else (res, {})
        if not isinstance(loss, Tensor) or loss.numel() != 1:
            shape = tuple(loss.shape) if isinstance(loss, Tensor) else ""
            raise FanInError(f"loss_fn must return a scalar tensor (the batch mean), got "
                             f"{type(loss).__name__}{shape}")
        return loss.reshape(()), dict(terms)

    def _gather_outputs(self, leaves: Mapping[int, Tensor]) -> list[Any]:
        """Branch outputs in branch order from each row's packed tensor."""
        outputs: list[Any] = [None] * self.placement.num_branches
        for row, leaf in leaves.items():
            held = self.placement.branches_of_row(row)
            for i, out in zip(held, unpack(leaf, self._row_layouts(row)), strict=True):
                outputs[i] = out
        return outputs

    def _post_receives(self, micro: list[Any]) -> list[dict[int, Any]]:
        p, out = self.placement, []
        for mb in micro:
            b = batch_rows(mb)
            shapes = {row: self._row_shape(row, b) for row in range(1, p.mesh_rows)}
            out.append({row: self.link.irecv(shape, p.rank_of(row, self.role.dp_coord), dtype)
                        for row, (shape, dtype) in shapes.items()})
        return out

    def _fusion_train(self, micro: list[Any], inputs: list[list[Any]], total: int) -> dict[str, Tensor]:
        p = self.placement
        recvs = self._post_receives(micro)  # pre-post every receive of every micro-batch
        local_packed, local_grads, sends, sums = [], [], [], {}
        rows_all = sum(batch_rows(mb) for mb in micro)
        for i, mb in enumerate(micro):
            last, b = i == len(micro) - 1, batch_rows(mb)
            leaves: dict[int, Tensor] = {}
            if self.stage is not None:
                local_packed.append(self._forward_packed(inputs[i], last))
                leaves[0] = local_packed[-1].detach().requires_grad_()
            for row, req in recvs[i].items():
                leaves[row] = req.wait().requires_grad_()
            outputs = self._gather_outputs(leaves)
            with self._sync_ctx(self.fusion, last):
                with self.autocast():
                    prediction = self.fusion(outputs, mb)
                loss, terms = self._loss(prediction, mb)
                (loss * (b * p.dp / total)).backward()
            for row in recvs[i]:  # ship remote gradients first
                g = leaves[row].grad if leaves[row].grad is not None else torch.zeros_like(leaves[row])
                sends.append(self.link.isend(g.contiguous(), dst=p.rank_of(row, self.role.dp_coord)))
            if 0 in leaves:
                g0 = leaves[0].grad
                local_grads.append(g0 if g0 is not None else torch.zeros_like(leaves[0]))
            for k, v in {**terms, "loss": loss}.items():  # on the device: no host sync a micro-batch
                v = torch.as_tensor(v).detach().float().mean().double() * (b / rows_all)
                sums[k] = sums[k] + v if k in sums else v
        if self.stage is not None:  # only now the fusion rank's own branches
            torch.autograd.backward(local_packed, local_grads)
        for req in sends:
            req.wait()
        return sums

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict(self, batch: Any) -> tuple[Any, list[Any]] | None:
        """No-gradient forward of a dp column batch -> ``(prediction, branch outputs)`` on the fusion rank
        (micro-batch by micro-batch, concatenated along the batch), ``None`` elsewhere."""
        rows = batch_rows(batch)
        self._agree(batch, rows)
        micro = split_rows(batch, self.micro_batches, rows)
        if not self.role.is_fusion:
            sends = []
            for mb in micro:
                outs = self.stage(to_device(self._inputs(mb), self.device))  # type: ignore[misc]
                packed = pack(outs, self._row_layouts(self.role.branch_coord)).contiguous()
                sends.append(self.link.isend(packed, dst=self.role.fusion_rank))
            for req in sends:
                req.wait()
            return None
        recvs = self._post_receives(micro)
        preds, outs_all = [], []
        for i, mb in enumerate(micro):
            leaves = {row: req.wait() for row, req in recvs[i].items()}
            outputs = self._gather_outputs(leaves)
            if self.stage is not None:
                for j, out in zip(self.role.branches, self.stage(to_device(self._inputs(mb), self.device)),
                                  strict=True):
                    outputs[j] = out
            preds.append(self.fusion(outputs, mb))  # type: ignore[misc]
            outs_all.append(outputs)
        return cat_rows(preds), cat_rows(outs_all)

    # ------------------------------------------------------------------ the rest of the Engine protocol
    def column_shard(self, x: Any) -> Any:
        """This dp column's slice of a global batch (``torch.tensor_split`` of every batch-first tensor)."""
        if self.placement.dp == 1:
            return x
        return split_rows(x, self.placement.dp, batch_rows(x))[self.role.dp_coord]

    def shard(self, rows: Sequence[int]) -> list[int]:
        """This dp column's rows of a global batch (the split of :meth:`column_shard`)."""
        if self.placement.dp == 1:
            return list(rows)
        return torch.tensor_split(torch.tensor(list(rows), dtype=torch.long), self.placement.dp)[
            self.role.dp_coord].tolist()

    def clip_grad_norm(self, max_norm: float) -> None:
        """``clip_grad_norm_`` over the whole model: every parameter counted once (dp column 0)."""
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        reduce = self.link.all_reduce if self.distributed else None
        clip_grads(grads, max_norm, self.device, reduce, count=self.role.dp_coord == 0)

    def gather(self, obj: Any) -> list[Any] | None:
        """Every rank's ``obj`` on global rank 0 (the writer), ``None`` elsewhere (collective)."""
        if not self.distributed:
            return [obj]
        parts: list[Any] | None = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
        dist.gather_object(obj, parts, dst=0)
        return parts

    def share(self, obj: Any) -> Any:
        """Global rank 0's (the writer's) ``obj`` on every rank (collective)."""
        if not self.distributed:
            return obj
        box = [obj if dist.get_rank() == 0 else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def checkpoint_state(self, optimizer: torch.optim.Optimizer | None
                         ) -> tuple[dict[str, Tensor], dict[str, Any] | None] | None:
        """:func:`parallel_backbones.checkpoint_gather.gather_checkpoint_state` (collective)."""
        return gather_checkpoint_state(self, optimizer)

    def load_checkpoint_state(self, model_state: Mapping[str, Tensor],
                              optimizer: torch.optim.Optimizer | None = None,
                              optimizer_state: Mapping[str, Any] | None = None) -> None:
        """A single-process checkpoint's weights into the whole model (every rank holds it; the placed
        parts share its parameters) and this rank's share of the name-keyed optimizer state."""
        load_engine_state(self, self.model, model_state, optimizer, optimizer_state)

    def synchronize(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        if self.distributed:
            dist.barrier()


__all__ = ["FanIn", "FanInError", "LossFn", "check_model"]
