"""The branch-parallel fan-in step: N branches on their ranks, one fusion rank per dp column.

Protocol (explicit point-to-point, correct by the order of messages alone, so NCCL's ignored tags
do not matter). For every micro-batch ``i`` of a dp column's batch:

* a branch rank runs its branches, packs their outputs (trajectories, logits, feature of each
  branch) into one contiguous ``[B_i, n_local * P]`` tensor and ``isend`` s a detached copy to the
  fusion rank; it later ``recv`` s the gradient of that tensor and calls
  ``torch.autograd.backward(packed, grad)``;
* the fusion rank pre-posts every ``irecv``, runs its own branches, cuts their outputs out of the
  graph, runs the fusion and the loss, backpropagates through the fusion only, ships each remote
  gradient, and only then runs the backward of its own branches (so no peer waits on rank 0's
  backbone).

With ``dp > 1`` each module set is wrapped in ``DistributedDataParallel`` over the mesh's ``dp``
group (no buffer sync before a forward: each replica keeps the BatchNorm statistics of its own shard, as a
process of a single-process run would, and no buffer broadcast precedes every micro-batch; checkpoints
hold dp column 0's); micro-batches accumulate under ``no_sync`` and the gradient all-reduce happens once a
step. Under ``autocast`` (bf16) the stages' forwards run in bf16, everything on the wire is float32
(``parallel_backbones.wire``) and the loss is computed in float32 (``ModelLoss``). The loss terms stay on
the device until the step's one reduction. The same placement runs inference with no gradients
(:meth:`FanInEngine.infer`). Messages go through a ``wire.Link``: tensors as they are (NCCL, gloo on CPU)
or staged through pinned CPU buffers (gloo with a CUDA device: several ranks sharing one GPU).
"""

from __future__ import annotations

import contextlib
import inspect
import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from parallel_backbones.checkpoint_gather import gather_checkpoint_state
from parallel_backbones.engine import ModelOutput, clip_grads, load_engine_state
from parallel_backbones.placement import Placement, RankRole
from parallel_backbones.wire import Layout, Link, pack, unpack

log = logging.getLogger("parallelnet.runner")

LossFn = Callable[[tuple[Tensor, Tensor], list[Any], Tensor], tuple[Tensor, dict[str, Tensor]]]


class _BranchStage(nn.Module):
    """The branches one rank holds; ``forward(images [B, n_local, 3, H, W], state [B, 3]) -> list``."""

    def __init__(self, branches: Sequence[nn.Module]) -> None:
        super().__init__()
        self.branches = nn.ModuleList(branches)

    def forward(self, images: Tensor, state: Tensor) -> list[Any]:
        return [branch(images[:, j], state) for j, branch in enumerate(self.branches)]


class _FusionStage(nn.Module):
    """``model.fusion`` as its own module (for DDP), calling ``model.fuse(hypotheses)``."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.fusion = model.fusion
        object.__setattr__(self, "_fuse", model.fuse)  # not a submodule: keeps branch params out

    def forward(self, hypotheses: list[Any]) -> tuple[Tensor, Tensor]:
        return self._fuse(hypotheses)


def check_fusion_parameters(model: nn.Module) -> None:
    """Every parameter must live in ``model.branches`` or ``model.fusion`` (what the runner places)."""
    placed = {id(p) for p in model.branches.parameters()} | {id(p) for p in model.fusion.parameters()}
    stray = [name for name, p in model.named_parameters() if id(p) not in placed]
    if stray:
        raise ValueError(
            "the branch-parallel runner places model.branches[i] and model.fusion; these parameters belong "
            f"to neither and would not be trained: {stray[:5]}. Move them into model.fusion."
        )


class FanInEngine:
    """One rank's part of the branch-parallel model.

    Every rank builds the *whole* model with the same seed (identical to a single process's
    initialisation) and the engine keeps the parts its role needs on ``device``.

    Args:
        model: has ``.branches`` (``nn.ModuleList``; ``branch(images [B,3,H,W], state [B,3])`` returns a
            NamedTuple of ``[B, ...]`` tensors), ``.fusion`` and ``.fuse(list[outputs]) -> (traj, logits)``.
        placement: the validated layout.
        role: this rank's role (from :meth:`Placement.role_from_mesh`).
        loss_fn: ``loss_fn((traj, logits), hypotheses, target) -> (loss, terms)`` (fusion rank only).
        device: this rank's device.
        micro_batches: ``m``; each column batch is cut into ``m`` GPipe micro-batches.
        dp_group: the mesh's ``dp`` process group (required when ``placement.dp > 1``).
        autocast: a context manager factory wrapped around the stages' training forwards (bf16); the
            loss function computes in float32 whatever it is given.
        compile_mode: ``torch.compile`` this rank's stages (after DDP wrapping) with this mode
            (``"default"``, ``"reduce-overhead"``, ``"max-autotune"``); ``None``: eager.
    """

    def __init__(
        self,
        model: nn.Module,
        placement: Placement,
        role: RankRole,
        loss_fn: LossFn | None,
        device: torch.device,
        micro_batches: int = 1,
        dp_group: dist.ProcessGroup | None = None,
        autocast: Callable[[], contextlib.AbstractContextManager[Any]] = contextlib.nullcontext,
        compile_mode: str | None = None,
    ) -> None:
        if micro_batches < 1:
            raise ValueError(f"micro_batches must be >= 1, got {micro_batches}")
        if len(model.branches) != placement.num_branches:
            raise ValueError(f"model has {len(model.branches)} branches, placement {placement.num_branches}")
        check_fusion_parameters(model)
        self.model = model
        self.placement = placement
        self.role = role
        self.loss_fn = loss_fn
        self.device = device
        self.micro_batches = micro_batches
        self.dp_group = dp_group
        self.autocast = autocast
        self.link = Link(device, staged=device.type == "cuda" and dist.get_backend() == "gloo")
        self.is_writer = role.is_writer
        self.min_batch = placement.dp  # every dp column needs a sample
        self.names = {id(p): n for n, p in model.named_parameters()}
        self.stage: nn.Module | None = None
        self.fusion: nn.Module | None = None
        if role.branches:
            self.stage = _BranchStage([model.branches[i] for i in role.branches]).to(device)
        if role.is_fusion:
            self.fusion = _FusionStage(model).to(device)
        self.ddp = placement.dp > 1
        if self.ddp:
            if dp_group is None:
                raise ValueError("placement.dp > 1 needs the mesh's dp process group")
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [device.index] if device.type == "cuda" else None
            # replicas keep their own BatchNorm statistics: no buffer sync before each forward (torch
            # >= 2.14 names it forward_sync_buffers, deprecating broadcast_buffers; their init sync copies
            # buffers that the same seed made equal anyway)
            params = inspect.signature(DDP.__init__).parameters
            no_sync = {"forward_sync_buffers": False} if "forward_sync_buffers" in params else {
                "broadcast_buffers": False}
            if self.stage is not None:
                self.stage = DDP(self.stage, process_group=dp_group, device_ids=ids, **no_sync)
            if self.fusion is not None:
                self.fusion = DDP(self.fusion, process_group=dp_group, device_ids=ids, **no_sync)
        if compile_mode is not None:
            mode = None if compile_mode == "default" else compile_mode
            for mod in (self.stage, self.fusion):
                if mod is not None:
                    mod.compile(mode=mode)
        self._layout: Layout | None = None

    # ------------------------------------------------------------------ parameters
    def named_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        """This rank's trainable parameters under the full model names (``branches.{i}.*``, ``fusion.*``)."""
        seen: set[int] = set()
        for mod in (self.stage, self.fusion):
            if mod is None:
                continue
            for p in mod.parameters():
                if id(p) not in seen:
                    seen.add(id(p))
                    yield self.names[id(p)], p

    def parameters(self) -> list[nn.Parameter]:
        return [p for _, p in self.named_parameters()]

    def train(self, mode: bool = True) -> FanInEngine:
        for mod in (self.stage, self.fusion):
            if mod is not None:
                mod.train(mode)
        return self

    def eval(self) -> FanInEngine:
        return self.train(False)

    # ------------------------------------------------------------------ helpers
    def column_shard(self, x: Tensor) -> Tensor:
        """This dp column's slice of a global-batch tensor (``torch.tensor_split`` along dim 0)."""
        if self.placement.dp == 1:
            return x
        return torch.tensor_split(x, self.placement.dp)[self.role.dp_coord]

    def local_images(self, images: Tensor) -> Tensor:
        """``[B, N, 3, H, W]`` (all branches) or ``[B, n_local, ...]`` -> this rank's ``[B, n_local, ...]``"""
        n_local = len(self.role.branches)
        if images.shape[1] == n_local:
            return images
        if images.shape[1] == self.placement.num_branches:
            return images[:, list(self.role.branches)]
        if n_local == 0:  # a dedicated fusion rank: only the probe looks at its images
            return images[:, :0]
        raise ValueError(
            f"images have {images.shape[1]} branch planes; expected {self.placement.num_branches} (all) "
            f"or {n_local} (this rank's branches {self.role.branches})"
        )

    def _probe(self, images: Tensor, state: Tensor) -> Layout:
        """Learn the output layout of one branch from a 1-sample eval-mode forward (once)."""
        if self._layout is None:
            branch = self.model.branches[self.role.branches[0] if self.role.branches else 0]
            was_training = branch.training
            dev = next(branch.parameters()).device
            img = images[:1, 0].to(dev) if images.shape[1] else None
            if img is None:
                raise ValueError(
                    "the fusion rank needs the images' shape once to learn the branch output layout"
                )
            with torch.no_grad():
                branch.eval()
                out = branch(img, state[:1].to(dev))
                branch.train(was_training)
            self._layout = Layout.of(out)
        return self._layout

    def _micro(self, *tensors: Tensor) -> list[tuple[Tensor, ...]]:
        m = min(self.micro_batches, tensors[0].shape[0])
        splits = [torch.tensor_split(t, m) for t in tensors]
        return list(zip(*splits, strict=True))

    def _remote_rows(self) -> list[int]:
        return [r for r in range(1, self.placement.mesh_rows)] if self.role.is_fusion else []

    def _sync_ctx(self, module: nn.Module | None, last: bool) -> contextlib.AbstractContextManager:
        if self.ddp and module is not None and not last:
            return module.no_sync()
        return contextlib.nullcontext()

    # ------------------------------------------------------------------ training
    def train_step(
        self, images: Tensor, state: Tensor, target: Tensor, global_batch: int | None = None
    ) -> dict[str, float]:
        """Forward and backward of one dp column batch; gradients land in ``.grad`` (no optimizer step).

        Args:
            images: ``[B_col, N or n_local, 3, H, W]`` (uint8 or float) of this dp column.
            state: ``[B_col, 3]``.
            target: ``[B_col, 12, 2]`` (used on the fusion rank only).
            global_batch: samples over all dp columns (default ``B_col * dp``); each micro-batch's loss
                is weighted ``B_i * dp / global_batch`` so the DDP average is the global-batch mean.

        Returns:
            The global batch's mean loss ``{"loss": ...}`` on every rank (a collective); on the fusion ranks
            also every other loss term, averaged over the dp columns. One host synchronisation a step.
        """
        b_col = images.shape[0]
        total = global_batch or b_col * self.placement.dp
        local = self.local_images(images)
        terms = None
        if self.role.is_fusion:
            terms = self._fusion_train(local, images, state, target, total)
        else:
            self._branch_train(local, state)
        return self._reduce_terms(terms, b_col)

    def _reduce_terms(self, terms: dict[str, Tensor] | None, b_col: int) -> dict[str, float]:
        """Sum the loss over every rank (and the other terms over the fusion ranks' dp group), then read
        all of it to the host at once."""
        dev, f64 = self.link.reduce_device, torch.float64
        if terms is None:  # a branch rank: it only takes part in the sum
            stats = torch.zeros(2, device=dev, dtype=f64)
        else:
            count = torch.tensor(b_col, device=dev, dtype=f64)
            stats = torch.stack([terms["loss"].to(dev, f64) * b_col, count])
        stats = self.link.all_reduce(stats)
        keys = [k for k in (terms or {}) if k != "loss"]
        if terms is None or not keys:
            return {"loss": float(stats[0] / stats[1])}
        vec = torch.stack([terms[k].to(dev, torch.float64) for k in keys])
        if self.placement.dp > 1:  # the fusion ranks of all columns: mean of every term over the columns
            summed = self.link.all_reduce(torch.cat([vec * b_col, vec.new_tensor([b_col])]), self.dp_group)
            vec = summed[:-1] / summed[-1]
        values = torch.cat([stats, vec]).tolist()
        return {"loss": values[0] / values[1], **dict(zip(keys, values[2:], strict=True))}

    def _branch_train(self, local: Tensor, state: Tensor) -> None:
        fusion_rank = self.role.fusion_rank
        micro = self._micro(local, state)
        outs: list[Tensor] = []
        sends = []
        for i, (img, st) in enumerate(micro):
            with self._sync_ctx(self.stage, last=i == len(micro) - 1), self.autocast():
                packed = pack(self.stage(_to(img, self.device), _to(st, self.device)))
            sends.append(self.link.isend(packed.detach().contiguous(), dst=fusion_rank))
            outs.append(packed)
        if self.ddp:  # one backward: one DDP all-reduce, overlapped with the backward
            grads = [self.link.recv(p.shape, src=fusion_rank) for p in outs]
            torch.autograd.backward(outs, grads)
        else:  # backward of micro-batch i while the fusion rank still works on i+1
            for p in outs:
                torch.autograd.backward(p, self.link.recv(p.shape, src=fusion_rank))
        for req in sends:
            req.wait()

    def _fusion_train(
        self, local: Tensor, images: Tensor, state: Tensor, target: Tensor, total: int
    ) -> dict[str, Tensor]:
        layout = self._probe(images, state)
        p = self.placement
        micro = self._micro(local, state, target)
        rows = self._remote_rows()
        # pre-post every receive of every micro-batch
        recvs = [{row: self.link.irecv((img.shape[0], len(p.branches_of_row(row)) * layout.width),
                                       src=p.rank_of(row, self.role.dp_coord)) for row in rows}
                 for img, _, _ in micro]
        local_packed: list[Tensor] = []
        local_grads: list[Tensor] = []
        sends = []
        sums: dict[str, Tensor] = {}
        for i, (img, st, tgt) in enumerate(micro):
            last = i == len(micro) - 1
            leaves: dict[int, Tensor] = {}
            if self.stage is not None:
                with self._sync_ctx(self.stage, last), self.autocast():
                    packed = pack(self.stage(_to(img, self.device), _to(st, self.device)))
                local_packed.append(packed)
                leaves[0] = packed.detach().requires_grad_()
            for row, req in recvs[i].items():
                leaves[row] = req.wait().requires_grad_()
            hyps: list[Any] = []
            for row in range(p.mesh_rows):
                if row in leaves:
                    hyps.extend(unpack(leaves[row], layout, len(p.branches_of_row(row))))
            weight = img.shape[0] * p.dp / total
            with self._sync_ctx(self.fusion, last):
                with self.autocast():
                    fused = self.fusion(hyps)
                loss, terms = self.loss_fn(fused, hyps, _to(tgt, self.device))  # float32 (ModelLoss)
                (loss * weight).backward()
            for row in rows:  # ship remote gradients first
                leaf = leaves[row]
                g = leaf.grad if leaf.grad is not None else torch.zeros_like(leaf)
                sends.append(self.link.isend(g.contiguous(), dst=p.rank_of(row, self.role.dp_coord)))
            if 0 in leaves:
                g0 = leaves[0].grad
                local_grads.append(g0 if g0 is not None else torch.zeros_like(leaves[0]))
            frac = img.shape[0] / local.shape[0]
            for k, v in {**terms, "loss": loss}.items():  # on the device: no host sync a micro-batch
                v = torch.as_tensor(v).detach().float().mean().double() * frac
                sums[k] = sums[k] + v if k in sums else v
        if self.stage is not None:  # only now the fusion rank's own backbones
            torch.autograd.backward(local_packed, local_grads)
        for req in sends:
            req.wait()
        return sums

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def infer(
        self, images: Tensor, state: Tensor, return_hypotheses: bool = False
    ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, list[Any]] | None:
        """Branch-parallel forward of one dp column batch with no gradients.

        Returns ``(trajectories [B,K,12,2], logits [B,K])`` on the fusion rank (plus the N branch
        outputs with ``return_hypotheses``), ``None`` elsewhere.
        """
        local = self.local_images(images)
        p = self.placement
        if not self.role.is_fusion:
            sends = []
            for img, st in self._micro(local, state):
                packed = pack(self.stage(_to(img, self.device), _to(st, self.device)))
                sends.append(self.link.isend(packed.contiguous(), dst=self.role.fusion_rank))
            for req in sends:
                req.wait()
            return None
        layout = self._probe(images, state)
        trajs, logits, all_hyps = [], [], []
        for img, st in self._micro(local, state):
            reqs = [(len(p.branches_of_row(row)),
                     self.link.irecv((img.shape[0], len(p.branches_of_row(row)) * layout.width),
                                     src=p.rank_of(row, self.role.dp_coord)))
                    for row in self._remote_rows()]
            hyps: list[Any] = []
            if self.stage is not None:
                hyps.extend(self.stage(_to(img, self.device), _to(st, self.device)))
            for n, req in reqs:
                hyps.extend(unpack(req.wait(), layout, n))
            t, lg = self.fusion(hyps)
            trajs.append(t)
            logits.append(lg)
            all_hyps.append(hyps)
        traj, lg = torch.cat(trajs), torch.cat(logits)
        if not return_hypotheses:
            return traj, lg
        merged = [
            type(h0)(*[torch.cat([mb[j][f] for mb in all_hyps]) for f in range(len(h0))])
            for j, h0 in enumerate(all_hyps[0])
        ]
        return traj, lg, merged

    # ------------------------------------------------------------------ the Engine protocol
    def shard(self, rows: Sequence[int]) -> list[int]:
        """This dp column's rows of a global batch (the split of :meth:`column_shard`)."""
        if self.placement.dp == 1:
            return list(rows)
        return torch.tensor_split(torch.tensor(list(rows), dtype=torch.long), self.placement.dp)[
            self.role.dp_coord
        ].tolist()

    def predict(self, images: Tensor, state: Tensor) -> ModelOutput | None:
        """:meth:`infer` with the hypotheses, as a ``ModelOutput`` (fusion ranks; ``None`` elsewhere)."""
        res = self.infer(images, state, return_hypotheses=True)
        return None if res is None else ModelOutput(res[0], res[1], res[2])

    def clip_grad_norm(self, max_norm: float) -> None:
        """``clip_grad_norm_`` over the whole model: every parameter counted once (dp column 0)."""
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        clip_grads(grads, max_norm, self.device, self.link.all_reduce, count=self.role.dp_coord == 0)

    def gather(self, obj: Any) -> list[Any] | None:
        """Every rank's ``obj`` on global rank 0 (the writer), ``None`` elsewhere (collective)."""
        parts: list[Any] | None = [None] * dist.get_world_size() if dist.get_rank() == 0 else None
        dist.gather_object(obj, parts, dst=0)
        return parts

    def share(self, obj: Any) -> Any:
        """Global rank 0's (the writer's) ``obj`` on every rank (collective)."""
        box = [obj if dist.get_rank() == 0 else None]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def checkpoint_state(
        self, optimizer: torch.optim.Optimizer | None
    ) -> tuple[dict[str, Tensor], dict[str, Any] | None] | None:
        """:func:`parallel_backbones.checkpoint_gather.gather_checkpoint_state` (collective)."""
        return gather_checkpoint_state(self, optimizer)

    def load_checkpoint_state(
        self,
        model_state: Mapping[str, Tensor],
        optimizer: torch.optim.Optimizer | None = None,
        optimizer_state: Mapping[str, Any] | None = None,
    ) -> None:
        """The single-process checkpoint's weights into the whole model (every rank holds it; the placed
        parts share its parameters) and this rank's share of the name-keyed optimizer state."""
        load_engine_state(self, self.model, model_state, optimizer, optimizer_state)

    def synchronize(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        dist.barrier()


def _to(x: Tensor, device: torch.device) -> Tensor:
    """``x`` on ``device``; a copy from pinned host memory overlaps with the work already queued."""
    return x.to(device, non_blocking=True)
