"""The fan-in picture: where the branch-parallel runner puts each branch and the fusion, drawn from the
runner's own ``Placement`` (``parallel_backbones.placement``), and what crosses between ranks.

    fig = plot_fan_in(["drivable+lane", "lane+agents", "drivable", "agents"], world_size=4)
    save_figure(fig, Path("docs/figures/fan-in.png"))      # parallelnet visualize fan-in

One column a rank (labelled with its rank and mesh coordinates): the branches it runs, each a MobileNetV2
over its layer raster proposing ``K_b`` hypotheses; solid arrows are the hypotheses and pooled features
sent to the fusion rank, dashed arrows the gradients sent back after the fusion's backward.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

from parallel_backbones.placement import Placement  # noqa: E402

RANK_COLOURS = ("#dbe9f6", "#fde0c5", "#d9f0d3", "#eadcf0", "#f6e8b1", "#f4d6d6", "#d6eef0", "#e8e8e8")


def _box(ax: plt.Axes, x: float, y: float, w: float, h: float, text: str, colour: str,
         weight: str = "normal", size: float = 8.5) -> None:
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, boxstyle="round,pad=0.02,rounding_size=0.05",
                                fc=colour, ec="#444444", lw=0.9))
    ax.text(x, y, text, ha="center", va="center", fontsize=size, weight=weight)


def _arrow(ax: plt.Axes, start: tuple[float, float], end: tuple[float, float], dashed: bool) -> None:
    ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=10, lw=1.1,
                                 color="#b03030" if dashed else "#2060a0",
                                 linestyle=(0, (4, 3)) if dashed else "solid",
                                 connectionstyle="arc3,rad=0.12" if dashed else "arc3,rad=-0.05"))


def plot_fan_in(branch_layers: Sequence[str], world_size: int, k_b: int = 5, k: int = 5) -> plt.Figure:
    """The layout of ``len(branch_layers)`` branches on ``world_size`` ranks (``Placement.from_world``;
    raises ``PlacementError`` where the runner would refuse it), one rank a column."""
    placement = Placement.from_world(len(branch_layers), world_size)
    roles = [placement.role_of_rank(r) for r in range(placement.world_size)]
    n_cols = len(roles)
    fig, ax = plt.subplots(figsize=(2.3 * n_cols + 0.6, 5.2))
    ax.set_xlim(-0.2, n_cols + 0.2)
    ax.set_ylim(-0.15, 5.0)
    ax.axis("off")
    fusion_at = {d: (placement.rank_of(0, d) + 0.5, 1.0) for d in range(placement.dp)}
    for col, role in enumerate(roles):
        cx = col + 0.5
        ax.add_patch(FancyBboxPatch((col + 0.04, 0.35), 0.92, 4.35,
                                    boxstyle="round,pad=0.0,rounding_size=0.04",
                                    fc=RANK_COLOURS[col % len(RANK_COLOURS)], ec="none", alpha=0.55))
        ax.text(cx, 4.55, f"rank {role.rank}\n(branch row {role.branch_coord}, dp {role.dp_coord})",
                ha="center", va="center", fontsize=8.5, weight="bold")
        held, fusion_xy = role.branches, fusion_at[role.dp_coord]
        remote = role.rank != role.fusion_rank
        for j, b in enumerate(held):
            y = 3.55 - j * (2.0 / max(len(held), 1))
            _box(ax, cx, y, 0.84, 0.55, f"branch {b}: {branch_layers[b]}\nMobileNetV2 -> {k_b} hyps", "white",
                 size=7.5)
            if remote:
                _arrow(ax, (cx - 0.1, y - 0.3), (fusion_xy[0] + 0.2, fusion_xy[1] + 0.3), dashed=False)
                _arrow(ax, (fusion_xy[0] + 0.3, fusion_xy[1] + 0.3), (cx + 0.1, y - 0.3), dashed=True)
            else:
                _arrow(ax, (cx, y - 0.3), (fusion_xy[0], fusion_xy[1] + 0.3), dashed=False)
    for xy in fusion_at.values():
        _box(ax, *xy, 0.9, 0.55, f"Set Transformer fusion\n+ loss -> {k} modes", "#fff3b0", "bold", 8)
    ax.plot([], [], color="#2060a0", label=f"forward: each branch's {k_b} hypotheses + pooled feature")
    ax.plot([], [], color="#b03030", ls="--", label="backward: their gradients, after the fusion's backward")
    ax.legend(loc="lower center", bbox_to_anchor=(0.5, -0.08), ncol=2, fontsize=8, frameon=False)
    fusion_ranks = ", ".join(str(int(x - 0.5)) for x, _ in fusion_at.values())
    ax.set_title(f"ParallelNet's fan-in: {len(branch_layers)} branches on {placement.world_size} ranks "
                 f"(fusion on rank{'s' if placement.dp > 1 else ''} {fusion_ranks})", fontsize=10)
    return fig
