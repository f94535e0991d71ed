"""Layer rasterizer: the devkit's agent-centred bird's-eye-view layers, pixel for pixel, fast.

The five base layers of the nuScenes devkit's ``InputRepresentation``, each an ``H x W x 3`` uint8 image:
``drivable``, ``ped_crossing``, ``walkway`` (``StaticLayerRasterizer``'s ``get_map_mask`` crops), ``lane``
(``draw_lanes_in_agent_frame``: lanes near the agent coloured by heading, heading-up) and ``agents``
(``AgentBoxesWithFadedHistory``). Composites (``"drivable+lane"``) follow ``Rasterizer.combine``.

    ras = LayerRasterizer(dataroot, "v1.0-mini", RasterConfig.preset("paper"))
    layers = ras.base_layers(instance, sample)  # {name: (H, W, 3) uint8}
    images = ras.branch_images(instance, sample, ["drivable+lane", "agents"])  # [2, 3, H, W] uint8

``RasterConfig.engine``: ``direct`` (default; each map prepared once, per sample only culling and the
devkit's rounding, so the pixels agree) or ``canvas`` / ``canvas_all`` (crops of per-map tiles drawn once:
faster, approximate). ``base_layers_batch`` gives ``base_layers``' pixels for many samples at once. A
rasterizer pickles into DataLoader workers without the ``NuScenes`` object. How it works and the measured
parity: docs/data.md.

The package by concern (this module re-exports the public names): ``config``, ``geometry``,
``annotations``, ``map_tables``, ``static``, ``lanes``, ``agents``, ``canvas``, ``windows``, ``rasterizer``
(``LayerRasterizer``) and ``parity`` (the devkit's own rendering and the comparison).
"""

from data.raster.annotations import AnnotationTable
from data.raster.canvas import CanvasCache, MapCanvas, lane_color_table
from data.raster.config import (
    BASE_LAYERS,
    CATEGORY_COLORS,
    RASTER_ENGINES,
    RASTER_PRESETS,
    STATIC_COLORS,
    TARGET_COLOR,
    RasterConfig,
    RasterSettings,
    UnknownTokenError,
    combine,
    compose_branches,
    parse_layer_name,
)
from data.raster.geometry import clip_rings_to_square, lane_colors, quaternion_yaw_wxyz
from data.raster.map_tables import MapTables
from data.raster.parity import (
    LANE_HUE_GOAL_DEG,
    PARITY_GOALS,
    devkit_base_layers,
    parity_problems,
    parity_report,
)
from data.raster.rasterizer import LayerRasterizer

__all__ = [
    "BASE_LAYERS",
    "CATEGORY_COLORS",
    "LANE_HUE_GOAL_DEG",
    "PARITY_GOALS",
    "RASTER_ENGINES",
    "RASTER_PRESETS",
    "STATIC_COLORS",
    "TARGET_COLOR",
    "AnnotationTable",
    "CanvasCache",
    "LayerRasterizer",
    "MapCanvas",
    "MapTables",
    "RasterConfig",
    "RasterSettings",
    "UnknownTokenError",
    "clip_rings_to_square",
    "combine",
    "compose_branches",
    "devkit_base_layers",
    "lane_color_table",
    "lane_colors",
    "parity_problems",
    "parity_report",
    "parse_layer_name",
    "quaternion_yaw_wxyz",
]
