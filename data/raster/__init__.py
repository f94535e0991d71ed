"""Layer rasterizer: the devkit's agent-centred bird's-eye-view layers, pixel for pixel, fast.

The five base layers are those the nuScenes devkit's ``InputRepresentation`` draws
(``nuscenes/prediction/input_representation``), each as its own ``H x W x 3`` uint8 image:

- ``drivable`` (white), ``ped_crossing`` (slate grey), ``walkway`` (blue): ``StaticLayerRasterizer``'s
  ``get_map_mask`` crops, flipped and cropped as the devkit does;
- ``lane``: lanes and lane connectors whose polygon meets the 100 m square around the agent, discretised at
  1 m, drawn segment by segment with ``cv2.line(thickness=5)`` coloured by heading relative to the agent
  (hue = angle difference + pi), then rotated heading-up as ``draw_lanes_in_agent_frame`` does;
- ``agents``: ``AgentBoxesWithFadedHistory`` boxes (target red, vehicles yellow, objects violet, humans and
  animals orange; older boxes fade when ``seconds_of_history > 0``).

``RasterConfig.engine`` chooses how the map layers are made: ``direct`` (default) as described next;
``canvas`` / ``canvas_all`` crop drivable and lanes (``canvas_all``: all four map layers) from per-map tiles
drawn once (``MapCanvas``), faster but approximate (see docs/data.md for the measured parity).

Where the devkit scans every map record per sample, this module prepares each map once (polygon vertices
and bounding boxes, lanes discretised with their yaws and bucketed in an 8 m grid) and per sample only culls
by bounding box, transforms the few vertices that matter with numpy and fills them with OpenCV, using the
same rounding and truncation as the devkit so the pixels agree. ``base_layers_batch`` does the array work
of many samples at once (what is left per sample is the OpenCV drawing), with the same pixels as
``base_layers``; ``PredictionDataset`` uses it for the batches a ``DataLoader`` fetches. Annotations are
held as compact arrays, so a rasterizer pickles into DataLoader workers without the ``NuScenes`` object.

Composites (``"drivable+lane"``) follow the devkit's ``Rasterizer.combine``: later non-black pixels
overwrite earlier ones.

The package by concern (this module re-exports the public names): ``config`` (``RasterConfig``,
``RasterSettings``, layer names, colours, ``combine``), ``geometry`` (devkit-equivalent vectorised helpers),
``annotations`` (``AnnotationTable``), ``map_tables`` (``MapTables``: each map prepared once), ``static``,
``lanes``, ``agents`` (each layer's drawing), ``canvas`` (the canvas engines), ``windows`` (rotations and
windowed warps), ``rasterizer`` (``LayerRasterizer``: the orchestration) and ``parity`` (the devkit's own
rendering and the comparison).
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
