"""Placement: which layouts are accepted, who holds what, and roles derived from DeviceMeshes built by real
gloo ranks (the shared 4-rank job, tests/rank_jobs.py; 16-rank meshes: torch's fake backend in one process,
the one exception)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from parallel_backbones.placement import Placement, PlacementError


@pytest.mark.parametrize(
    ("n", "world", "dedicated", "rows", "dp"),
    [
        (4, 1, False, [(0, 1, 2, 3)], 1),
        (4, 2, False, [(0, 1), (2, 3)], 1),
        (4, 3, False, [(0,), (1,), (2, 3)], 1),  # the fusion rank gets the lighter share
        (4, 4, False, [(0,), (1,), (2,), (3,)], 1),
        (4, 8, False, [(0,), (1,), (2,), (3,)], 2),
        (4, 12, False, [(0,), (1,), (2,), (3,)], 3),
        (4, 5, True, [(), (0,), (1,), (2,), (3,)], 1),
        (4, 3, True, [(), (0, 1), (2, 3)], 1),
        (4, 10, True, [(), (0,), (1,), (2,), (3,)], 2),
        (5, 3, False, [(0,), (1, 2), (3, 4)], 1),
    ],
)
def test_layouts_that_fit(n: int, world: int, dedicated: bool, rows: list[tuple[int, ...]], dp: int) -> None:
    p = Placement.from_world(n, world, dedicated_fusion=dedicated)
    assert p.world_size == world
    assert p.dp == dp
    assert [p.branches_of_row(r) for r in range(p.mesh_rows)] == rows
    roles = [p.role_of_rank(r) for r in range(p.world_size)]
    # every dp column holds every branch exactly once, and has exactly one fusion rank
    for d in range(dp):
        column = [r for r in roles if r.dp_coord == d]
        held = sorted(b for r in column for b in r.branches)
        assert held == list(range(n))
        assert sum(r.is_fusion for r in column) == 1
        fusion = next(r for r in column if r.is_fusion)
        assert all(r.fusion_rank == fusion.rank for r in column)
        assert all(r.column_ranks == tuple(c.rank for c in column) for r in column)
    assert sum(r.is_writer for r in roles) == 1
    assert roles[0].is_writer
    # DDP groups: the ranks of one mesh row hold the same branches
    for r in roles:
        assert all(roles[q].branches == r.branches for q in r.dp_ranks)
        assert len(r.dp_ranks) == dp


@pytest.mark.parametrize(
    ("n", "world", "dp", "dedicated", "expect"),
    [
        (4, 6, None, False, "cannot place 4 branches on 6 ranks"),
        (4, 7, None, False, "1, 2, 3, 4 ranks"),
        (4, 9, None, True, "dedicated fusion"),
        (4, 6, 4, False, "with dp=4"),
        (2, 5, None, False, "4, 6, 8"),
    ],
)
def test_bad_layouts_are_refused_with_the_layouts_that_fit(
    n: int, world: int, dp: int | None, dedicated: bool, expect: str
) -> None:
    with pytest.raises(PlacementError, match=expect) as info:
        Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
    assert "Layouts that fit" in str(info.value)


def test_refusal_suggests_an_explicit_dp_that_works() -> None:
    with pytest.raises(PlacementError, match="dp=2") as info:
        Placement.from_world(4, 6)
    # and the suggestion really is accepted: 3 branch rows x 2 replicas
    assert "dist.dp" in str(info.value)
    p = Placement.from_world(4, 6, dp=2)
    assert (p.branch_degree, p.dp) == (3, 2)


def test_invalid_degrees() -> None:
    with pytest.raises(PlacementError, match="exceeds the 2 branches"):
        Placement(num_branches=2, branch_degree=3)
    with pytest.raises(PlacementError, match="dp must be a positive integer"):
        Placement(num_branches=2, branch_degree=1, dp=0)
    with pytest.raises(PlacementError, match="world size must be a positive integer"):
        Placement.from_world(4, 0)


def test_fitting_world_sizes_all_accepted() -> None:
    for dedicated in (False, True):
        for world in Placement.fitting_world_sizes(4, dedicated):
            assert Placement.from_world(4, world, dedicated_fusion=dedicated).world_size == world


# (num_branches, dp, dedicated fusion) layouts of one 4-rank world, each built as a mesh by real gloo ranks:
# hybrid 2 rows x dp 2, dp from the world size, uneven rows beside a dedicated fusion rank, dedicated fusion
# with dp 2 (one row holding all four branches)
FOUR_RANK_LAYOUTS = [(4, 2, False), (2, None, False), (4, None, True), (4, 2, True)]


def mesh_task(folder: Path) -> None:
    """One real gloo rank of the shared 4-rank job (``tests/rank_jobs.py``): every layout of
    ``FOUR_RANK_LAYOUTS`` as a mesh, its role from its coordinate."""
    import json

    rank, world = dist.get_rank(), dist.get_world_size()
    seen = []
    for n, dp, dedicated in FOUR_RANK_LAYOUTS:
        p = Placement.from_world(n, world, dp=dp, dedicated_fusion=dedicated)
        mesh = p.build_mesh("cpu")
        role = p.role_from_mesh(mesh)
        assert role == p.role_of_rank(rank), (p.describe(), role)
        dp_ranks = tuple(dist.get_process_group_ranks(mesh["dp"].get_group()))
        column = tuple(dist.get_process_group_ranks(mesh["branch"].get_group()))
        assert dp_ranks == role.dp_ranks and column == role.column_ranks, (p.describe(), role)
        # the mesh's groups really connect this rank's peers: a sum over each group
        for group, members in ((mesh["dp"].get_group(), dp_ranks), (mesh["branch"].get_group(), column)):
            x = torch.tensor([float(rank)])
            dist.all_reduce(x, group=group)
            assert x.item() == sum(members), (p.describe(), members, x.item())
        seen.append({"layout": p.describe(), "rank": role.rank, "fusion": role.is_fusion,
                     "branches": list(role.branches), "dp": list(dp_ranks), "column": list(column)})
    try:
        Placement.from_world(4, 3).build_mesh("cpu")
    except PlacementError as err:
        assert "process group has 4 ranks but the layout needs 3" in str(err), err
    else:
        raise AssertionError("a 3-rank layout was built on a 4-rank process group")
    (folder / f"rank{rank}.json").write_text(json.dumps(seen))


RANK_TASKS = {4: ("mesh_task",)}


def test_roles_from_meshes_built_by_real_gloo_ranks(rank_job) -> None:  # noqa: ANN001
    """Four real gloo processes build the mesh of each 4-rank layout (above) and derive their roles from
    their coordinates; the mesh's groups are the DDP and fan-in groups, and a layout of another size is
    refused."""
    import json

    folder = rank_job(4, "tests.test_placement:mesh_task")
    per_rank = [json.loads((folder / f"rank{r}.json").read_text()) for r in range(4)]
    for k, (n, dp, dedicated) in enumerate(FOUR_RANK_LAYOUTS):
        p = Placement.from_world(n, 4, dp=dp, dedicated_fusion=dedicated)
        rows = [r[k] for r in per_rank]
        assert [r["rank"] for r in rows] == list(range(4))
        assert sum(r["fusion"] for r in rows) == p.dp  # one fusion rank a dp column
        assert sorted(b for r in rows for b in r["branches"]) == sorted(list(range(n)) * p.dp)
        for r in rows:  # each rank's groups as the placement computes them
            role = p.role_of_rank(r["rank"])
            groups = (tuple(r["dp"]), tuple(r["column"]))
            assert groups == (role.dp_ranks, role.column_ranks), (p.describe(), r)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("n", "world", "dedicated"), [(4, 16, False), (3, 16, True)])
def test_roles_of_sixteen_rank_meshes_with_the_fake_backend(n: int, world: int, dedicated: bool) -> None:
    """The one test here without real processes (README, Development): 16-rank meshes would need 16
    processes, so one process plays each rank in turn on torch's fake backend (no communication)."""
    from torch.testing._internal.distributed.fake_pg import FakeStore

    p = Placement.from_world(n, world, dedicated_fusion=dedicated)
    for rank in range(world):
        dist.init_process_group("fake", store=FakeStore(), rank=rank, world_size=world)
        try:
            mesh = p.build_mesh("cpu")
            role = p.role_from_mesh(mesh)
            assert role == p.role_of_rank(rank)
            assert tuple(dist.get_process_group_ranks(mesh["dp"].get_group())) == role.dp_ranks
            assert tuple(dist.get_process_group_ranks(mesh["branch"].get_group())) == role.column_ranks
        finally:
            dist.destroy_process_group()


def test_labels_name_the_role() -> None:
    p3 = Placement.from_world(4, 3)
    roles = [p3.role_of_rank(r) for r in range(p3.world_size)]
    assert "fusion" in roles[0].label and "branch 0" in roles[0].label
    assert "branches 2,3" in roles[2].label and "fusion" not in roles[2].label
