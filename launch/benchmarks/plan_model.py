"""The throughput model of a fan-in step: predicted seconds a step of a layout from measured costs and a
link model (docs/distributed.md, "Planning a layout"). Pure functions of their inputs, no torch.

    costs = Costs.of(train_json["costs"])          # what ``launch.benchmarks.costs`` measured
    link = LinkModel.named("nvlink", "infiniband", gpus_per_node=8)
    step_s(LayoutPlan(rows=2, dp=4, micro=2), costs, link, batch=256, slowdown=1.0)

A call of ``B`` samples costs ``a + k B`` (the least-squares line through the measurements at ``B``,
``B/2`` and ``B/4``); a message of ``n`` bytes costs ``latency + n / bandwidth``; a ring all-reduce over
``d`` ranks ``2 (d - 1) (latency + n / (d bandwidth))``; a gradient sync the same at ``LinkModel.sync``
where one was measured (a CPU's all-reduce right after compute). ``slowdown`` (``W / capacity(W)`` on a
CPU, 1 on GPUs) stretches every computation. The fan-in step is simulated micro-batch by micro-batch in
the runner's order (``parallel_backbones.runner``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# bandwidth (GB/s, one direction, what NCCL/gloo reach, not the data sheet) and latency (us) a message
LINKS: dict[str, tuple[float, float]] = {
    "loopback": (2.0, 40.0),      # gloo over TCP on one machine (the CPU runs)
    "pcie": (12.0, 10.0),         # PCIe 4.0 x16 peer-to-peer through the host bridge
    "nvlink": (300.0, 4.0),       # NVLink 4 (H100 SXM), NCCL point-to-point
    "infiniband": (23.0, 6.0),    # HDR 200 Gb/s a GPU (GPUDirect RDMA)
    "ethernet": (1.1, 60.0),      # 10 GbE
}


DDP_BUCKET_BYTES = 25 * 2**20  # DistributedDataParallel's default bucket_cap_mb


@dataclass(frozen=True)
class Affine:
    """Seconds of one call on ``b`` samples: ``a + k b``."""

    a: float
    k: float

    @classmethod
    def fit(cls, full: float, half: float, batch: int, half_batch: int) -> Affine:
        """Through the measurements at ``batch`` and ``half_batch`` (``fit_points`` of the two)."""
        return cls.fit_points([(batch, full), (half_batch, half)])

    @classmethod
    def fit_points(cls, points: list[tuple[float, float]]) -> Affine:
        """The least-squares line through ``(samples, seconds)`` points with ``a, k >= 0`` (a negative
        intercept is dropped and ``k`` refitted through the origin); one distinct size: ``a = 0``."""
        sizes = {b for b, _ in points}
        if len(sizes) < 2:
            return cls(0.0, sum(t / b for b, t in points) / len(points))
        mb = sum(b for b, _ in points) / len(points)
        mt = sum(t for _, t in points) / len(points)
        k = max(sum((b - mb) * (t - mt) for b, t in points) / sum((b - mb) ** 2 for b, _ in points), 0.0)
        a = mt - k * mb
        if a < 0:
            return cls(0.0, sum(b * t for b, t in points) / sum(b * b for b, _ in points))
        return cls(a, k)

    def __call__(self, b: float) -> float:
        return self.a + self.k * b if b > 0 else 0.0


@dataclass(frozen=True)
class Costs:
    """Measured inputs: per-branch cost (forward + backward) and forward share, the fusion + loss cost,
    the optimizer step over ``params`` parameters, the floats a sample each branch sends."""

    branches: tuple[Affine, ...]
    forward_share: tuple[float, ...]
    fusion: Affine
    branch_params: tuple[int, ...]
    fusion_params: int
    widths: tuple[int, ...]
    optimizer_s: float

    @classmethod
    def of(cls, c: dict[str, Any]) -> Costs:
        """From ``train.json``'s ``costs``: each call's line fitted through every measured size (``B``,
        ``B/2`` and, where measured, ``B/4``)."""
        sizes = {"B": c["batch"], "B/2": c["half_batch"], "B/4": c.get("quarter_batch", 0)}
        fit = lambda d: Affine.fit_points([(sizes[k], t) for k, t in d.items() if sizes.get(k)])  # noqa: E731
        return cls(tuple(fit(b["fwd_bwd_s"]) for b in c["branches"]),
                   tuple(min(max(b["fwd_s"] / b["fwd_bwd_s"]["B"], 0.05), 0.95) for b in c["branches"]),
                   fit(c["fusion"]["fwd_bwd_s"]), tuple(b["params"] for b in c["branches"]),
                   c["fusion"]["params"], tuple(b["width"] for b in c["branches"]), c["optimizer_s"])

    @property
    def params(self) -> int:
        return sum(self.branch_params) + self.fusion_params

    def optimizer(self, params: int) -> float:
        """The optimizer step over ``params`` parameters (linear in the count)."""
        return self.optimizer_s * params / self.params


@dataclass(frozen=True)
class LinkModel:
    """Bandwidth (bytes/s) and latency (s) within a node and across nodes; ranks fill nodes in order."""

    intra_bw: float
    intra_lat: float
    inter_bw: float
    inter_lat: float
    gpus_per_node: int = 8
    names: tuple[str, str] = ("", "")
    overlap: bool = False  # gradient all-reduces overlap the backward (NCCL on GPUs; not gloo on busy CPUs)
    sync: tuple[float, float] | None = None  # (bw, lat) of a gradient sync within a node, if measured apart

    @classmethod
    def named(cls, intra: str, inter: str, gpus_per_node: int = 8, overlap: bool = False,
              **override: float) -> LinkModel:
        """``LINKS[intra]`` / ``LINKS[inter]``, then ``intra_gbps``, ``intra_latency_us``, ``inter_gbps``,
        ``inter_latency_us`` overrides.

        :raises ValueError: an unknown link name or override."""
        for name in (intra, inter):
            if name not in LINKS:
                raise ValueError(f"link {name!r} is not one of {sorted(LINKS)} (or give link.*_gbps and "
                                 "link.*_latency_us)")
        bad = set(override) - {"intra_gbps", "intra_latency_us", "inter_gbps", "inter_latency_us"}
        if bad:
            raise ValueError(f"unknown link settings {sorted(bad)}: use link.intra, link.inter, "
                             "link.gpus_per_node, link.intra_gbps, link.intra_latency_us, link.inter_gbps, "
                             "link.inter_latency_us")
        (ib, il), (xb, xl) = LINKS[intra], LINKS[inter]
        g = override.get
        return cls(1e9 * g("intra_gbps", ib), 1e-6 * g("intra_latency_us", il), 1e9 * g("inter_gbps", xb),
                   1e-6 * g("inter_latency_us", xl), gpus_per_node, (intra, inter), overlap)

    def as_dict(self) -> dict[str, Any]:
        return {"intra": self.names[0], "inter": self.names[1], "intra_gbps": self.intra_bw / 1e9,
                "intra_latency_us": self.intra_lat * 1e6, "inter_gbps": self.inter_bw / 1e9,
                "inter_latency_us": self.inter_lat * 1e6, "gpus_per_node": self.gpus_per_node,
                "overlap": self.overlap,
                "sync_gbps": self.sync[0] / 1e9 if self.sync else None,
                "sync_latency_us": self.sync[1] * 1e6 if self.sync else None}

    def gradient_sync(self, nbytes: float, ranks: list[int], backward_s: float) -> float:
        """The exposed part of a DDP gradient all-reduce of ``nbytes``: all of it, or with ``overlap`` what
        the backward (``backward_s``) does not hide, at least the last bucket's. Within a node with
        ``sync`` measured (a CPU's all-reduce right after compute) the ring runs at that link."""
        if self.sync is not None and len({r // self.gpus_per_node for r in ranks}) <= 1:
            d, (bw, lat) = len(ranks), self.sync
            return 2 * (d - 1) * (lat + nbytes / (d * bw)) if d > 1 else 0.0
        full = self.all_reduce(nbytes, ranks)
        if not self.overlap:
            return full
        return max(full - backward_s, self.all_reduce(min(nbytes, DDP_BUCKET_BYTES), ranks))

    def _between(self, ranks: list[int]) -> tuple[float, float]:
        nodes = {r // self.gpus_per_node for r in ranks}
        return (self.intra_bw, self.intra_lat) if len(nodes) <= 1 else (self.inter_bw, self.inter_lat)

    def message(self, nbytes: float, a: int, b: int) -> float:
        bw, lat = self._between([a, b])
        return lat + nbytes / bw

    def all_reduce(self, nbytes: float, ranks: list[int]) -> float:
        d = len(ranks)
        if d <= 1:
            return 0.0
        bw, lat = self._between(ranks)
        return 2 * (d - 1) * (lat + nbytes / (d * bw))


@dataclass(frozen=True)
class LayoutPlan:
    """``rows`` branch rows (0: plain DDP of the whole model), ``dp`` replicas, ``micro`` micro-batches,
    ``dedicated``: a fusion-only row."""

    rows: int
    dp: int = 1
    micro: int = 1
    dedicated: bool = False

    @property
    def world(self) -> int:
        return (max(self.rows, 1) + int(self.dedicated)) * self.dp if self.rows else self.dp

    @property
    def name(self) -> str:
        if self.rows == 0:
            return "single" if self.dp == 1 else f"ddp x{self.dp}"
        fusion = " + fusion rank" if self.dedicated else ""
        dp = f" x dp {self.dp}" if self.dp > 1 else ""
        return f"{self.rows} branch row{'s' if self.rows > 1 else ''}{fusion}{dp}, m={self.micro}"


def row_blocks(n: int, rows: int) -> list[list[int]]:
    """The branches of each row, as ``parallel_backbones.placement.Placement`` cuts them (balanced
    contiguous blocks, the larger ones last)."""
    base, extra = divmod(n, rows)
    sizes = [base] * (rows - extra) + [base + 1] * extra
    starts = [sum(sizes[:i]) for i in range(rows)]
    return [list(range(s, s + z)) for s, z in zip(starts, sizes, strict=True)]


def _ddp_step(p: LayoutPlan, c: Costs, link: LinkModel, batch: int, slow: float) -> float:
    b = batch / p.dp
    compute = sum(f(b) for f in c.branches) + c.fusion(b)
    backward = slow * sum(f(b) * (1 - phi) for f, phi in zip(c.branches, c.forward_share, strict=True))
    return slow * (compute + c.optimizer(c.params)) + link.gradient_sync(4 * c.params, list(range(p.dp)),
                                                                         backward)


@dataclass
class _Row:
    """One mesh row of one dp column in the simulation."""

    branches: list[int]
    rank: int
    fwd: float = 0.0
    bwd: float = 0.0
    nbytes: float = 0.0
    done: float = 0.0
    params: int = 0
    arrivals: list[float] = field(default_factory=list)


def _rows(p: LayoutPlan, c: Costs, link: LinkModel, b: float, slow: float) -> list[_Row]:
    rows = [_Row([], 0)] if p.dedicated else []
    rows += [_Row(bl, 0) for bl in row_blocks(len(c.branches), p.rows)]
    for i, r in enumerate(rows):
        r.rank = i * p.dp  # dp column 0 (rank_of(row, 0))
        r.fwd = slow * sum(c.branches[j](b) * c.forward_share[j] for j in r.branches)
        r.bwd = slow * sum(c.branches[j](b) * (1 - c.forward_share[j]) for j in r.branches)
        r.nbytes = 4 * b * sum(c.widths[j] for j in r.branches)
        r.params = sum(c.branch_params[j] for j in r.branches) + (c.fusion_params if i == 0 else 0)
    return rows


def _fan_in_step(p: LayoutPlan, c: Costs, link: LinkModel, batch: int, slow: float) -> float:
    """The runner's order: remote rows run every micro-batch's forward and send it; the fusion rank runs
    its own branches' forward of micro-batch i, waits for i, fuses, ships the gradients; remote rows run
    the backward of i once its gradient arrived (all at once under dp > 1); the fusion rank's own
    backward comes last. Then the loss all-reduce, the dp gradient all-reduce and the optimizer."""
    m, b = p.micro, batch / p.dp / p.micro
    rows = _rows(p, c, link, b, slow)
    home, remote = rows[0], rows[1:]
    for r in remote:
        r.arrivals = [(i + 1) * r.fwd + link.message(r.nbytes, r.rank, 0) for i in range(m)]
    t, sent = 0.0, []
    for i in range(m):
        t = max([t + home.fwd] + [r.arrivals[i] for r in remote]) + slow * c.fusion(b)
        sent.append(t)
    home.done = t + m * home.bwd
    for r in remote:
        back = link.message(r.nbytes, 0, r.rank)
        bt = m * r.fwd
        if p.dp > 1:
            bt = max(bt, sent[-1] + back) + m * r.bwd
        else:
            for s in sent:
                bt = max(bt, s + back) + r.bwd
        r.done = bt
    ranks = [r.rank + d for r in rows for d in range(p.dp)]
    end = max(r.done for r in rows) + link.all_reduce(16, ranks)
    grads = max(link.gradient_sync(4 * r.params, [r.rank + d for d in range(p.dp)], m * r.bwd) for r in rows)
    return end + grads + slow * max(c.optimizer(r.params) for r in rows)


def step_s(p: LayoutPlan, c: Costs, link: LinkModel, batch: int, slowdown: float = 1.0) -> float:
    """Predicted seconds of one training step of ``p`` at global batch ``batch``."""
    if p.rows == 0:
        return _ddp_step(p, c, link, batch, slowdown)
    return _fan_in_step(p, c, link, batch, slowdown)


def layouts_at(world: int, n: int, micro: tuple[int, ...] = (1, 2, 4), batch: int = 0) -> list[LayoutPlan]:
    """Every layout of ``world`` ranks that the placement accepts (rows <= n, ``W = (rows [+1]) x dp``),
    plain DDP, each fan-in layout with each ``micro`` (a micro-batch needs a sample)."""
    out = [LayoutPlan(0, world)]
    for ded in (False, True):
        for rows in range(1, n + 1):
            if world % (rows + int(ded)) or (world == 1 and not ded):
                continue
            dp = world // (rows + int(ded))
            for m in micro:
                if not batch or batch >= dp * m:
                    out.append(LayoutPlan(rows, dp, m, ded))
    return [p for p in out if not batch or batch >= p.dp]


def samples_per_s(p: LayoutPlan, c: Costs, link: LinkModel, batch: int, slowdown: float = 1.0) -> float:
    return batch / step_s(p, c, link, batch, slowdown)
