"""Where each branch and the fusion live: a validated description of the parallel layout.

A :class:`Placement` (like torchtitan's ``ParallelDims``) is a small frozen dataclass checked once, before
any work, that answers every "who does what" question on a 2-D ``DeviceMesh`` ``("branch", "dp")``
(row-major: ``rank = branch_coord * dp + dp_coord``). Row 0 of each dp column is its *fusion rank* (it also
holds branches unless ``dedicated_fusion``); the ranks of one branch row replicate it with DDP over
``mesh["dp"]``, dp column ``j`` trains on shard ``j`` of the global batch. Which branches a row holds is
``rows`` when given (placement by cost, ``parallel_backbones.cost_placement``), else balanced contiguous
blocks by index. :meth:`Placement.from_world` chooses the geometry for a world size, or refuses listing the
layouts that fit; ``DistConfig`` is the ``[dist]`` table of a run config. Roles are derived from the mesh
at every start, never from stored rank numbers. The rules and their rationale: ``docs/runner.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from torch.distributed.device_mesh import DeviceMesh

MESH_DIM_NAMES: tuple[str, str] = ("branch", "dp")


class PlacementError(ValueError):
    """A layout that cannot be built; the message lists the layouts that fit."""


@dataclass(frozen=True)
class RankRole:
    """What one rank does under a :class:`Placement`.

    Attributes:
        rank: global rank.
        world_size: number of ranks.
        branch_coord: coordinate along the mesh's ``"branch"`` dimension (0 = fusion rank).
        dp_coord: coordinate along ``"dp"`` (the data-parallel column, i.e. the batch shard).
        branches: indices of the branches this rank runs (may be empty on a dedicated fusion rank).
        is_fusion: whether this rank runs the fusion and the loss of its dp column.
        fusion_rank: global rank of the fusion rank of this rank's dp column.
        column_ranks: global ranks of this dp column, ordered by branch coordinate (fan-in peers).
        dp_ranks: global ranks sharing this rank's branch coordinate (its DDP group).
    """

    rank: int
    world_size: int
    branch_coord: int
    dp_coord: int
    branches: tuple[int, ...]
    is_fusion: bool
    fusion_rank: int
    column_ranks: tuple[int, ...]
    dp_ranks: tuple[int, ...]

    @property
    def is_writer(self) -> bool:
        """The one rank that writes metrics, progress and checkpoints (fusion rank of dp column 0)."""
        return self.is_fusion and self.dp_coord == 0

    @property
    def label(self) -> str:
        """Short human-readable role, used as the log prefix of every rank."""
        parts = []
        if self.is_fusion:
            parts.append("fusion")
        if self.branches:
            parts.append(
                "branch" + ("es " if len(self.branches) > 1 else " ") + ",".join(map(str, self.branches))
            )
        return f"rank {self.rank}/{self.world_size} [{' + '.join(parts)} | dp {self.dp_coord}]"


@dataclass(frozen=True)
class Placement:
    """A validated parallel layout of ``num_branches`` branches plus one fusion per dp column.

    Args:
        num_branches: number of branches ``N`` of the model.
        branch_degree: number of mesh rows that hold branches (``1 <= branch_degree <= N``).
        dp: data-parallel degree (number of replicas of each row; ``>= 1``).
        dedicated_fusion: give the fusion its own mesh row (row 0) instead of co-locating it
            with the first branches.
        rows: the branches of each branch row (``branch_degree`` non-empty tuples that partition
            ``0..N-1``); ``None``: contiguous blocks by index, the larger ones on the last rows.
    """

    num_branches: int
    branch_degree: int
    dp: int = 1
    dedicated_fusion: bool = False
    rows: tuple[tuple[int, ...], ...] | None = None
    _rows: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n, b, dp = self.num_branches, self.branch_degree, self.dp
        for name, value in (("num_branches", n), ("branch_degree", b), ("dp", dp)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise PlacementError(f"{name} must be a positive integer, got {value!r}")
        if b > n:
            raise PlacementError(
                f"branch_degree {b} exceeds the {n} branches: a rank without a branch would idle. "
                f"Use branch_degree <= {n} (or dedicated_fusion for a fusion-only rank)."
            )
        rows: list[tuple[int, ...]] = [()] if self.dedicated_fusion else []
        rows.extend(self._checked_rows() if self.rows is not None else self.index_rows(n, b))
        object.__setattr__(self, "_rows", tuple(rows))

    @staticmethod
    def index_rows(n: int, b: int) -> list[tuple[int, ...]]:
        """Balanced contiguous blocks of ``n`` branches over ``b`` rows (``placement="index"``). With a
        co-located fusion the larger blocks go to the last rows, so row 0 (which also runs the fusion and
        the loss) carries the lightest branch load."""
        base, extra = divmod(n, b)
        sizes = [base] * (b - extra) + [base + 1] * extra
        starts = [sum(sizes[:i]) for i in range(b)]
        return [tuple(range(s, s + size)) for s, size in zip(starts, sizes, strict=True)]

    def _checked_rows(self) -> list[tuple[int, ...]]:
        rows = [tuple(int(i) for i in row) for row in (self.rows or ())]
        flat = sorted(i for row in rows for i in row)
        if len(rows) != self.branch_degree or flat != list(range(self.num_branches)) or not all(rows):
            raise PlacementError(
                f"placement {[list(r) for r in rows]} does not fit: give {self.branch_degree} non-empty "
                f"lists that together hold each branch 0..{self.num_branches - 1} once"
            )
        return [tuple(sorted(row)) for row in rows]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_world(
        cls,
        num_branches: int,
        world_size: int,
        dp: int | None = None,
        dedicated_fusion: bool = False,
    ) -> Placement:
        """Choose the layout for ``world_size`` ranks, or raise :class:`PlacementError`.

        Without ``dp``: ``W <= N`` gives one row per rank (several branches a rank when ``W < N``);
        ``W`` a multiple of ``N`` gives ``N`` rows x ``W / N`` replicas. With ``dedicated_fusion`` the
        same rules apply to ``W - dp`` branch ranks. An explicit ``dp`` accepts any
        ``W = b x dp (+ dp)`` with ``b <= N``.
        """
        n = num_branches
        if not isinstance(world_size, int) or world_size < 1:
            raise PlacementError(f"world size must be a positive integer, got {world_size!r}")
        if not isinstance(n, int) or n < 1:
            raise PlacementError(f"num_branches must be a positive integer, got {n!r}")
        rows_extra = 1 if dedicated_fusion else 0
        if dp is not None:
            if not isinstance(dp, int) or dp < 1:
                raise PlacementError(f"dp must be a positive integer, got {dp!r}")
            if world_size % dp == 0 and 1 <= world_size // dp - rows_extra <= n:
                return cls(n, world_size // dp - rows_extra, dp, dedicated_fusion)
        else:
            if dedicated_fusion:
                if 2 <= world_size <= n + 1:
                    return cls(n, world_size - 1, 1, True)
                if world_size % (n + 1) == 0:
                    return cls(n, n, world_size // (n + 1), True)
            else:
                if world_size <= n:
                    return cls(n, world_size, 1, False)
                if world_size % n == 0:
                    return cls(n, n, world_size // n, False)
        raise PlacementError(cls._refusal(n, world_size, dp, dedicated_fusion))

    @staticmethod
    def fitting_world_sizes(num_branches: int, dedicated_fusion: bool = False, max_dp: int = 4) -> list[int]:
        """World sizes :meth:`from_world` accepts without an explicit ``dp`` (dp up to ``max_dp``)."""
        n = num_branches
        if dedicated_fusion:
            sizes = list(range(2, n + 2)) + [(n + 1) * d for d in range(2, max_dp + 1)]
        else:
            sizes = list(range(1, n + 1)) + [n * d for d in range(2, max_dp + 1)]
        return sorted(set(sizes))

    @classmethod
    def _refusal(cls, n: int, world_size: int, dp: int | None, dedicated: bool) -> str:
        what = f"{world_size} rank{'s' if world_size != 1 else ''}"
        asked = f" with dp={dp}" if dp is not None else ""
        asked += " and a dedicated fusion rank" if dedicated else ""
        why = (f": without dist.dp, {n} branches take at most {n} ranks or a multiple of {n} ({n} x dp)"
               if dp is None and not dedicated else "")
        lines = [f"cannot place {n} branch{'es' if n != 1 else ''} on {what}{asked}{why}. Layouts that fit:"]
        lines.append(
            f"  - {', '.join(map(str, range(1, n + 1)))} ranks: "
            + (
                "one branch a rank"
                if n == 1
                else f"each rank holds {n}/W branches (W={n}: one branch a rank)"
            )
        )
        lines.append(
            "  - "
            + ", ".join(str(n * d) for d in range(2, 5))
            + f", ...: {n} branch ranks x dp (DDP inside each dp group)"
        )
        lines.append(
            "  - dedicated fusion rank (dist.dedicated_fusion=true): "
            + ", ".join(map(str, cls.fitting_world_sizes(n, True, 3)))
            + f", ... (W = b x dp + dp, b <= {n})"
        )
        if dp is None:
            divisors = [d for d in range(2, world_size + 1) if world_size % d == 0 and world_size // d <= n]
            if divisors and not dedicated:
                d = divisors[0]
                lines.append(
                    f"  - {world_size} ranks fit with dp={d} set: {world_size // d} branch rows x dp={d} "
                    f"(--set 'dist.placement=\"dp={d}\"')"
                )
        else:
            lines.append(
                f"  - with dp={dp} the world size must be b x {dp}{' + ' + str(dp) if dedicated else ''}"
                f" for some b in 1..{n}"
            )
        return "\n".join(lines)

    # ------------------------------------------------------------------ geometry
    @property
    def mesh_rows(self) -> int:
        """Size of the mesh's ``"branch"`` dimension (branch rows plus the dedicated fusion row)."""
        return len(self._rows)

    @property
    def mesh_shape(self) -> tuple[int, int]:
        """``(branch, dp)`` shape of the device mesh."""
        return (self.mesh_rows, self.dp)

    @property
    def world_size(self) -> int:
        """Number of ranks this layout needs."""
        return self.mesh_rows * self.dp

    def rank_of(self, branch_coord: int, dp_coord: int) -> int:
        """Global rank at mesh coordinate ``(branch_coord, dp_coord)``."""
        if not (0 <= branch_coord < self.mesh_rows and 0 <= dp_coord < self.dp):
            raise IndexError(f"mesh coordinate ({branch_coord}, {dp_coord}) outside {self.mesh_shape}")
        return branch_coord * self.dp + dp_coord

    def coords_of(self, rank: int) -> tuple[int, int]:
        """``(branch_coord, dp_coord)`` of a global rank."""
        if not 0 <= rank < self.world_size:
            raise IndexError(f"rank {rank} outside world size {self.world_size}")
        return divmod(rank, self.dp)

    def branches_of_row(self, branch_coord: int) -> tuple[int, ...]:
        """Branch indices held by mesh row ``branch_coord``."""
        return self._rows[branch_coord]

    def role(self, branch_coord: int, dp_coord: int) -> RankRole:
        """The :class:`RankRole` at a mesh coordinate."""
        rank = self.rank_of(branch_coord, dp_coord)
        return RankRole(
            rank=rank,
            world_size=self.world_size,
            branch_coord=branch_coord,
            dp_coord=dp_coord,
            branches=self._rows[branch_coord],
            is_fusion=branch_coord == 0,
            fusion_rank=self.rank_of(0, dp_coord),
            column_ranks=tuple(self.rank_of(r, dp_coord) for r in range(self.mesh_rows)),
            dp_ranks=tuple(self.rank_of(branch_coord, d) for d in range(self.dp)),
        )

    def role_of_rank(self, rank: int) -> RankRole:
        """The :class:`RankRole` of a global rank (row-major mesh)."""
        return self.role(*self.coords_of(rank))

    def describe(self) -> str:
        """One line, e.g. ``4 branches on 4 ranks: mesh (branch=4, dp=1), fusion co-located``."""
        fusion = "dedicated fusion rank" if self.dedicated_fusion else "fusion co-located with branch row 0"
        rows = "; ".join(
            f"row {i}: " + ("fusion" if not held else "branches " + ",".join(map(str, held)))
            for i, held in enumerate(self._rows)
        )
        return (
            f"{self.num_branches} branches on {self.world_size} rank(s): mesh (branch={self.mesh_rows}, "
            f"dp={self.dp}), {fusion} [{rows}]"
        )

    # ------------------------------------------------------------------ torch.distributed
    def build_mesh(self, device_type: str) -> DeviceMesh:
        """Create the ``("branch", "dp")`` ``DeviceMesh`` (default process group must be initialised)."""
        import torch.distributed as dist
        from torch.distributed.device_mesh import init_device_mesh

        if not dist.is_initialized():
            raise RuntimeError("initialise the default process group before building the device mesh")
        if dist.get_world_size() != self.world_size:
            raise PlacementError(
                f"the process group has {dist.get_world_size()} ranks but the layout needs "
                f"{self.world_size}: "
                f"{self.describe()}"
            )
        return init_device_mesh(device_type, self.mesh_shape, mesh_dim_names=MESH_DIM_NAMES)

    def role_from_mesh(self, mesh: DeviceMesh) -> RankRole:
        """This rank's role, derived from its coordinate in ``mesh`` (call at every start)."""
        if tuple(mesh.mesh_dim_names or ()) != MESH_DIM_NAMES or tuple(mesh.mesh.shape) != self.mesh_shape:
            raise PlacementError(
                f"mesh {tuple(mesh.mesh.shape)} {mesh.mesh_dim_names} does not match the layout "
                f"{self.mesh_shape} {MESH_DIM_NAMES}"
            )
        coord = mesh.get_coordinate()
        if coord is None:
            raise PlacementError("this rank is not part of the device mesh")
        role = self.role(int(coord[0]), int(coord[1]))
        import torch.distributed as dist

        if dist.get_rank() != role.rank:
            raise PlacementError(
                f"mesh coordinate {tuple(coord)} maps to rank {role.rank}, not {dist.get_rank()}"
            )
        return role


@dataclass
class DistConfig:
    """The ``[dist]`` table: how a run is laid out over processes (unused by single-process runs).

    ``placement`` is ``"auto"`` or a comma list of ``dp=N``, ``micro_batches=M``, ``dedicated_fusion``;
    :meth:`validate` parses it into ``dp``, ``micro_batches`` and ``dedicated_fusion`` (a field set to
    something else as well is an error), so code reads the fields only.
    """

    backend: str = "auto"  # auto (nccl with GPUs, else gloo) | gloo | nccl
    placement: str = "auto"  # auto, or a comma list such as "dp=2,micro_batches=2"
    dp: int = 0  # data-parallel replicas of the branch layout; 0 = automatic
    dedicated_fusion: bool = False  # the fusion gets a rank of its own
    micro_batches: int = 1
    cores: int = 0  # CPU threads per rank; 0 = automatic
    timeout_s: float = 300.0

    def validate(self) -> None:
        """Parse ``placement`` into the fields and check every value (``ValueError`` naming it)."""
        spec = self.placement.strip()
        parsed: dict[str, int | bool] = {}
        for item in (x.strip() for x in spec.split(",") if x.strip() and spec != "auto"):
            key, _, value = item.partition("=")
            try:
                if key in ("dp", "micro_batches"):
                    parsed[key] = int(value)
                elif key == "dedicated_fusion" and value in ("", "true", "1"):
                    parsed[key] = True
                else:
                    raise ValueError
            except ValueError:
                raise ValueError(
                    f"dist.placement={spec!r}: cannot read {item!r}; use 'auto' or a comma list of dp=N, "
                    "micro_batches=M, dedicated_fusion (e.g. 'dp=2,micro_batches=2')"
                ) from None
        defaults = DistConfig()
        for key, value in parsed.items():
            current = getattr(self, key)
            if current != getattr(defaults, key) and current != value:
                raise ValueError(
                    f"dist.placement={spec!r} sets {key}={value} but dist.{key}={current}; "
                    "set it in one place"
                )
            setattr(self, key, value)
        if self.micro_batches < 1 or self.dp < 0:
            raise ValueError(
                f"dist: micro_batches must be >= 1 and dp >= 0 (0 = automatic), got {self.micro_batches}, "
                f"{self.dp}"
            )
        if self.backend not in ("auto", "gloo", "nccl"):
            raise ValueError(f"dist.backend={self.backend!r}; choose auto, gloo or nccl")
        if self.cores < 0 or self.timeout_s <= 0:
            raise ValueError("dist.cores must be >= 0 (0 = automatic) and dist.timeout_s > 0")

    def placement_for(self, num_branches: int, world_size: int) -> Placement:
        """The layout of ``num_branches`` branches on ``world_size`` ranks, or ``PlacementError``."""
        return Placement.from_world(
            num_branches, world_size, dp=self.dp or None, dedicated_fusion=self.dedicated_fusion
        )
