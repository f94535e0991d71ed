"""``bench plan`` (launch/benchmarks/plan.py, plan_model.py): the model's formulas on costs whose answer is
known by hand, the layouts the placement accepts, link overrides. The command on a real ``bench train``
result is tested in tests/test_trace.py, on the traced benchmark's own train.json."""

from __future__ import annotations

import pytest

from launch.benchmarks.plan import link_of
from launch.benchmarks.plan_model import Affine, Costs, LayoutPlan, LinkModel, layouts_at, step_s
from parallel_backbones.placement import Placement, PlacementError

# 4 branches of 10 ms at any batch size (a = 0.01, k = 0: makes the arithmetic exact), forward a third
FLAT = Costs(branches=(Affine(0.01, 0.0),) * 4, forward_share=(0.25,) * 4, fusion=Affine(0.002, 0.0),
             branch_params=(1000,) * 4, fusion_params=0, widths=(10,) * 4, optimizer_s=0.004)
FREE = LinkModel(float("inf"), 0.0, float("inf"), 0.0, 8)


def test_single_and_ddp_are_the_sum_of_the_work() -> None:
    assert step_s(LayoutPlan(0, 1), FLAT, FREE, 8) == pytest.approx(0.04 + 0.002 + 0.004)
    slow = LinkModel.named("loopback", "loopback")
    ar = 2 * (2 - 1) * (slow.intra_lat + 4 * 4000 / (2 * slow.intra_bw))
    assert step_s(LayoutPlan(0, 2), FLAT, slow, 8) == pytest.approx(0.046 + ar)
    per_sample = Costs(**{**FLAT.__dict__, "branches": (Affine(0.0, 0.01),) * 4})
    assert step_s(LayoutPlan(0, 2), per_sample, FREE, 8) == pytest.approx(0.16 + 0.002 + 0.004)


def test_fan_in_over_free_links_is_the_busiest_row_plus_the_fusion() -> None:
    # 2 rows of 2 branches: 20 ms a row + the fusion's 2 ms; each rank steps half the parameters
    assert step_s(LayoutPlan(2, 1, 1), FLAT, FREE, 8) == pytest.approx(0.02 + 0.002 + 0.002)
    # 4 rows: one branch a rank, 10 ms + 2 ms + a quarter of the optimizer
    assert step_s(LayoutPlan(4, 1, 1), FLAT, FREE, 8) == pytest.approx(0.01 + 0.002 + 0.001)
    # a fixed cost a call: 2 micro-batches pay every call twice and hide nothing on the fusion rank
    assert step_s(LayoutPlan(2, 1, 2), FLAT, FREE, 8) > step_s(LayoutPlan(2, 1, 1), FLAT, FREE, 8)
    # the machine's slowdown stretches the computation, not the links
    assert step_s(LayoutPlan(2, 1, 1), FLAT, FREE, 8, slowdown=2.0) == pytest.approx(2 * 0.024)


def test_micro_batches_hide_the_remote_rows_behind_a_per_sample_cost() -> None:
    per_sample = Costs(**{**FLAT.__dict__, "branches": (Affine(0.0, 0.01 / 8),) * 4,
                          "fusion": Affine(0.0, 0.008 / 8)})
    dedicated = [step_s(LayoutPlan(4, 1, m, True), per_sample, FREE, 8) for m in (1, 2, 4)]
    assert dedicated[0] > dedicated[1] > dedicated[2]  # the fusion of i overlaps the forward of i + 1


def test_messages_cross_nodes_at_the_inter_node_link() -> None:
    link = LinkModel.named("nvlink", "infiniband", gpus_per_node=2)
    assert link.message(1e6, 0, 1) == pytest.approx(4e-6 + 1e6 / 300e9)
    assert link.message(1e6, 0, 2) == pytest.approx(6e-6 + 1e6 / 23e9)
    assert link.all_reduce(1e6, [0, 1, 2, 3]) == pytest.approx(6 * (6e-6 + 1e6 / (4 * 23e9)))


def test_layouts_are_the_ones_the_placement_accepts() -> None:
    for w in range(1, 17):
        for p in layouts_at(w, 4):
            assert p.world == w
            if p.rows:
                placed = Placement.from_world(4, w, dp=p.dp, dedicated_fusion=p.dedicated)
                assert (placed.branch_degree, placed.dp) == (p.rows, p.dp)
    assert {p.name for p in layouts_at(5, 4, micro=(1,))} == {
        "ddp x5", "1 branch row x dp 5, m=1", "4 branch rows + fusion rank, m=1"}
    with pytest.raises(PlacementError):
        Placement.from_world(4, 7)  # 7 ranks: no branch rows x dp but one row replicated 7 times
    assert [p.name for p in layouts_at(7, 4, micro=(1,))] == ["ddp x7", "1 branch row x dp 7, m=1"]
    assert [p.name for p in layouts_at(7, 4, micro=(1,), batch=4)] == []  # a replica needs a sample


def test_link_settings_override_and_refuse() -> None:
    link = link_of(["link.intra=pcie", "link.inter_gbps=50", "link.gpus_per_node=4"], cpu=False, cores=2)
    assert (link.names, link.inter_bw, link.gpus_per_node) == (("pcie", "infiniband"), 50e9, 4)
    assert link_of([], cpu=True, cores=2).names == ("loopback", "ethernet")
    for bad, match in (("model.width=1", "link.KEY"), ("link.intra=carrier-pigeon", "not one of"),
                       ("link.inter_gbps=fast", "not a number"), ("link.speed=3", "unknown link")):
        with pytest.raises(ValueError, match=match):
            link_of([bad], cpu=False, cores=2)


def _row(label: str, layout: str, sps: float, **extra: float) -> dict:
    return {"label": label, "layout": layout, "world": 2, "threads": 1, "samples_per_s": sps, "min": sps,
            "max": sps, "speedup": sps / 10, "bound": extra.pop("bound", float("nan")), **extra}


def test_the_goal_verdict_reads_capacity_and_the_rivals_of_the_same_run() -> None:
    from launch.benchmarks.report import efficiency_markdown, goal

    rows = [_row("DDP x2", "ddp", 15.0, capacity=1.8, of_capacity=0.83),
            _row("single process, 2 threads", "single", 14.0, capacity=1.8, of_capacity=0.78),
            _row("branch-parallel x2, m=1", "branch", 17.0, capacity=1.8, of_capacity=0.94, bound=1.9,
                 of_bound=0.89),
            _row("branch-parallel x2, m=2", "branch", 16.0, capacity=1.8, of_capacity=0.89, bound=1.9,
                 of_bound=0.84)]
    assert goal(rows).startswith("goal met: branch-parallel x2, m=1 at 0.94")
    rows[0]["samples_per_s"] = 18.0  # DDP ahead: not met, whatever the capacity says
    assert goal(rows).startswith("goal NOT met") and "not ahead of DDP x2 (18.0/s)" in goal(rows)
    rows[0]["samples_per_s"], rows[2]["of_capacity"] = 15.0, 0.85
    assert goal(rows).startswith("goal NOT met")
    assert goal([r for r in rows if r["layout"] != "branch"]).startswith("goal not measured")
    train = {"machine": {"date": "d", "processor": "cpu", "cores": 2, "torch": "t", "load_avg": 0.1},
             "batch": 32, "repeats": 6, "steps": 4, "rows": rows}
    plan = {"validation": [{"label": "DDP x2", "predicted_samples_per_s": 16.0,
                            "measured_samples_per_s": 15.0, "relative_error": 1 / 15}]}
    best = {"best": [{"world_size": w, "layout": "x", "predicted_samples_per_s": 10.0 * w, "why": "y"}
                     for w in range(1, 65)]}
    text = efficiency_markdown(train, plan, best)
    assert "| branch-parallel x2, m=1 | 2 | 17.0 (17.0..17.0) | 1.70x | 1.80x | 0.85 | 1.90 | 0.89 |" in text
    assert "| DDP x2 | 16.0 | 15.0 | +7% |" in text and "6 interleaved rounds of 4 steps" in text
    assert [line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| ") and
            line.endswith("| y |")] == ["1", "4", "8", "16", "64"]


def test_on_gpus_the_gradient_all_reduce_hides_behind_the_backward_but_its_last_bucket() -> None:
    heavy = Costs(**{**FLAT.__dict__, "branch_params": (20_000_000,) * 4})  # 320 MB of gradients
    slow_link = LinkModel.named("pcie", "pcie")
    hidden = LinkModel.named("pcie", "pcie", overlap=True)
    full = slow_link.all_reduce(4 * heavy.params, [0, 1])
    backward = 4 * 0.01 * 0.75
    assert step_s(LayoutPlan(0, 2), heavy, slow_link, 8) == pytest.approx(0.046 + full)
    exposed = max(full - backward, hidden.all_reduce(25 * 2**20, [0, 1]))
    assert step_s(LayoutPlan(0, 2), heavy, hidden, 8) == pytest.approx(0.046 + exposed)
    assert link_of([], cpu=False, cores=2).overlap and not link_of([], cpu=True, cores=2).overlap


def test_a_call_is_the_least_squares_line_through_every_measured_size() -> None:
    line = Affine.fit_points([(32, 0.1 + 32 * 0.003), (16, 0.1 + 16 * 0.003), (8, 0.1 + 8 * 0.003)])
    assert (line.a, line.k) == (pytest.approx(0.1), pytest.approx(0.003))
    assert Affine.fit_points([(4, 0.02)]) == Affine(0.0, 0.005)  # one size: per sample
    falling = Affine.fit_points([(32, 0.05), (16, 0.06)])  # noise that makes a call cheaper at B than B/2
    assert falling.k == 0.0 and falling.a == pytest.approx(0.055)
    through_origin = Affine.fit_points([(32, 0.32), (16, 0.08)])  # a negative intercept: k alone
    assert through_origin == Affine(0.0, pytest.approx((32 * 0.32 + 16 * 0.08) / (32**2 + 16**2)))
    # B/4 in the costs: three points, the same fit; without it (older train.json) the two
    costs = {"batch": 32, "half_batch": 16, "quarter_batch": 8, "optimizer_s": 0.01,
             "branches": [{"fwd_bwd_s": {"B": 0.196, "B/2": 0.148, "B/4": 0.124}, "fwd_s": 0.05, "params": 10,
                           "width": 3}],
             "fusion": {"fwd_bwd_s": {"B": 0.02, "B/2": 0.01}, "params": 1}}
    fitted = Costs.of(costs)
    assert fitted.branches[0].a == pytest.approx(0.1) and fitted.branches[0].k == pytest.approx(0.003)
    assert (fitted.fusion.a, fitted.fusion.k) == (pytest.approx(0.0, abs=1e-12), pytest.approx(0.02 / 32))


def test_the_cpu_link_is_the_measured_gloo_all_reduce() -> None:
    from launch.benchmarks.plan import measured_link

    bw, lat = 0.5e9, 100e-6  # 2 ranks: A(n) = 2 lat + n / bw; after compute 4x slower and 10 ms later
    ms = {"idle": [1e3 * (2 * lat + n / bw) for n in (8e6, 1e6)],
          "after_compute": [1e3 * (0.01 + 4 * n / bw) for n in (8e6, 1e6)]}
    capacity = {"1": {"capacity": 1.0},
                "2": {"capacity": 1.9, "allreduce": {"bytes": [8_000_000, 1_000_000], **ms}}}
    assert measured_link(capacity) == (pytest.approx(bw), pytest.approx(lat))
    assert measured_link(capacity, "after_compute") == (pytest.approx(bw / 4), pytest.approx(0.005))
    link = link_of([], cpu=True, cores=2, capacity=capacity)
    assert link.names == ("measured", "ethernet") and link.all_reduce(8e6, [0, 1]) == pytest.approx(0.0162)
    assert link.gradient_sync(8e6, [0, 1], 1.0) == pytest.approx(0.074)  # the sync after compute
    assert link.message(1e6, 0, 1) == pytest.approx(lat + 1e6 / bw)  # messages: the idle transport
    ddp = 0.046 + link.gradient_sync(4 * FLAT.params, [0, 1], 0.0)
    assert step_s(LayoutPlan(0, 2), FLAT, link, 8) == pytest.approx(ddp)
    assert link_of(["link.intra=loopback"], cpu=True, cores=2, capacity=capacity).names[0] == "loopback"
    assert link_of([], cpu=False, cores=2, capacity=capacity).names[0] == "nvlink"
    assert measured_link({"1": {"capacity": 1.0}}) is None


def test_a_capacity_above_w_is_drift_not_a_speed_up() -> None:
    from launch.benchmarks.plan import slowdown_of, validate

    result = {"batch": 8, "capacity": {"1": {"capacity": 1.0}, "2": {"capacity": 2.2}},
              "rows": [{"layout": "branch", "label": "b", "world": 2, "threads": 1, "micro_batches": 1,
                        "samples_per_s": 100.0}]}
    slow = slowdown_of(result, cpu=True)
    assert slow(1) == 1.0 and slow(2) == 1.0 and slow(4) == 2.0  # clamped at W, flat beyond the top
    (row,) = validate(result, FLAT, FREE, slow)
    assert row["predicted_samples_per_s"] == pytest.approx(8 / step_s(LayoutPlan(2, 1, 1), FLAT, FREE, 8))
