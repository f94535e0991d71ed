"""Raster configuration and layer names: the base layers, their colours, the geometry (``RasterConfig``),
branch layer names and composites (the devkit's ``Rasterizer.combine``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import cv2
import numpy as np

BASE_LAYERS: tuple[str, ...] = ("drivable", "lane", "ped_crossing", "walkway", "agents")
"""The base layer names, in the order the cache stores them."""
RASTER_ENGINES: tuple[str, ...] = ("direct", "canvas", "canvas_all")
CANVAS_STATIC: dict[str, tuple[str, ...]] = {
    "direct": (),
    "canvas": ("drivable",),
    "canvas_all": ("drivable", "ped_crossing", "walkway"),
}
"""Static layers each engine crops from the map canvas (the others are drawn per sample)."""

# The devkit's colours (StaticLayerRasterizer / agents.default_colors), RGB.
STATIC_COLORS: dict[str, tuple[int, int, int]] = {
    "drivable": (255, 255, 255),
    "ped_crossing": (119, 136, 153),
    "walkway": (0, 0, 255),
}
MAP_LAYER_OF: dict[str, str] = {
    "drivable": "drivable_area",
    "ped_crossing": "ped_crossing",
    "walkway": "walkway",
}
TARGET_COLOR = (255, 0, 0)
CATEGORY_COLORS: tuple[tuple[int, int, int], ...] = ((255, 255, 0), (204, 0, 204), (255, 153, 51))
CAT_VEHICLE, CAT_OBJECT, CAT_HUMAN, CAT_UNKNOWN = 0, 1, 2, -1
LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
BUFFER_S = 0.15  # PredictHelper's time buffer


class UnknownTokenError(LookupError):
    """An instance or sample token that is not in the dataset."""


@dataclass(frozen=True, kw_only=True)
class RasterConfig:
    """Geometry of the agent-centred rasters (the devkit's parameter names and defaults).

    The square the devkit renders before cropping is ``2 * max(meters_*)`` wide; the output is
    ``(meters_ahead + meters_behind) / resolution`` rows by ``(meters_left + meters_right) / resolution``
    columns, agent heading up.
    """

    resolution: float = 0.1  # metres per pixel
    meters_ahead: float = 40.0
    meters_behind: float = 10.0
    meters_left: float = 25.0
    meters_right: float = 25.0
    seconds_of_history: float = 0.0  # agents layer: 0 = the current moment only (the paper's setting)
    lane_radius: float = 50.0  # lanes whose polygon meets this half-side square are drawn (devkit: 50)
    lane_discretization: float = 1.0  # metres between lane poses (devkit: 1)
    lane_thickness: int = 5  # cv2.line thickness in pixels (devkit: 5)
    # "direct" (default): every map layer drawn per sample with the devkit's order and rounding (meets the
    # parity goals); "canvas": map layers cropped from per-map pre-rendered tiles (about 1.8x faster at
    # 300 px, but below the parity goals on ped_crossing/walkway; see docs/data.md)
    engine: str = "direct"

    def __post_init__(self) -> None:
        if not self.resolution > 0:
            raise ValueError(f"RasterConfig.resolution must be > 0 metres/pixel, got {self.resolution}")
        for name in ("meters_ahead", "meters_behind", "meters_left", "meters_right", "seconds_of_history"):
            if getattr(self, name) < 0:
                raise ValueError(f"RasterConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.engine not in RASTER_ENGINES:
            raise ValueError(f"RasterConfig.engine must be one of {RASTER_ENGINES}, got {self.engine!r}")
        if self.image_size[0] <= 0 or self.image_size[1] <= 0:
            raise ValueError(f"RasterConfig gives an empty image {self.image_size}; increase meters_*")

    # --- derived geometry, computed with the devkit's own expressions -------------------------------
    @property
    def side_meters(self) -> float:
        """Side of the square patch rendered before cropping (devkit: ``2 * max(meters_*)``)."""
        return 2 * max(self.meters_ahead, self.meters_behind, self.meters_left, self.meters_right)

    @property
    def side_pixels(self) -> int:
        """Side in pixels of the square canvas (devkit: ``int(side / resolution)``)."""
        return int(self.side_meters / self.resolution)

    @property
    def crop(self) -> tuple[slice, slice]:
        """Row and column slices of the canvas that form the output (devkit ``get_crops``)."""
        p = self.side_pixels
        rows = slice(0, int((self.meters_ahead + self.meters_behind) / self.resolution))
        cols = slice(
            int(p / 2 - (self.meters_left / self.resolution)),
            int(p / 2 + (self.meters_right / self.resolution)),
        )
        return rows, cols

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of every layer image."""
        rows, cols = self.crop
        return rows.stop - rows.start, cols.stop - cols.start

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RasterConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown RasterConfig keys {sorted(unknown)}; valid: {sorted(known)}")
        return cls(**d)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> RasterConfig:
        """``devkit``: 0.1 m/px, 500 x 500. ``paper``: 300 x 300 over the same 50 m x 50 m field of view."""
        if name not in RASTER_PRESETS:
            raise ValueError(f"unknown raster preset {name!r}; valid: {sorted(RASTER_PRESETS)}")
        return cls(**{**asdict(RASTER_PRESETS[name]), **overrides})


RASTER_PRESETS: dict[str, RasterConfig] = {
    "devkit": RasterConfig(),
    "paper": RasterConfig(resolution=50.0 / 300.0),
}


def parse_layer_name(name: str) -> tuple[str, ...]:
    """Split a branch layer name (``"drivable"``, ``"lane+agents"``) into base layer names.

    :param name: one base layer name or several joined by ``+`` (drawn in that order, later on top).
    :return: the base names, e.g. ``("lane", "agents")``.
    :raises ValueError: an empty or unknown part, listing the valid names.
    """
    parts = tuple(p.strip() for p in str(name).split("+"))
    bad = [p for p in parts if p not in BASE_LAYERS]
    if not parts or bad:
        raise ValueError(
            f"unknown layer name {name!r} (bad part(s): {bad or [name]}); valid base layers: "
            f"{', '.join(BASE_LAYERS)}; composites join them with '+', e.g. 'drivable+lane', 'lane+agents'"
        )
    return parts


def combine(images: list[np.ndarray]) -> np.ndarray:
    """The devkit's ``Rasterizer.combine``: overlay images in order; a later pixel wins where it is not black.

    "Black" is the devkit's test: ``cv2.cvtColor(img, COLOR_BGR2GRAY) == 0``.

    :param images: list of (H, W, 3) uint8.
    :return: (H, W, 3) uint8.
    """
    out = np.zeros_like(images[0])
    for img in images:
        img = np.ascontiguousarray(img)
        cv2.copyTo(img, cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), out)  # copies where grey != 0
    return out


def compose_branches(layers: dict[str, np.ndarray], names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Branch images from base layers by the devkit's combine rule.

    :param layers: ``{base name: (H, W, 3) uint8}``.
    :param names: branch layer names (see ``parse_layer_name``).
    :return: [n_branches, 3, H, W] uint8.
    """
    if not names:
        raise ValueError("no branch layer names given; e.g. ['drivable+lane', 'lane+agents', 'drivable']")
    out = []
    for name in names:
        parts = parse_layer_name(name)
        img = layers[parts[0]] if len(parts) == 1 else combine([layers[p] for p in parts])
        out.extend(cv2.split(np.ascontiguousarray(img)))  # HWC -> 3 planes, much faster than a transpose copy
    return np.stack(out).reshape(len(names), 3, *out[0].shape)


@dataclass
class RasterSettings:
    """Raster geometry (mapped onto ``data.raster.RasterConfig``). The field of view stays the devkit's;
    ``image_size`` sets the pixel count (500 px devkit, 300 px paper), so resolution = 50 m / image_size."""

    image_size: int = 300
    meters_ahead: float = 40.0
    meters_behind: float = 10.0
    meters_left: float = 25.0
    meters_right: float = 25.0
    seconds_of_history: float = 0.0  # agents layer history; 0 = the current moment (the paper)

    @property
    def resolution(self) -> float:
        return (self.meters_ahead + self.meters_behind) / self.image_size

    def to_raster_config(self) -> RasterConfig:
        """The ``data.raster.RasterConfig`` of these settings (same field of view, ``image_size`` rows)."""
        rc = RasterConfig(
            resolution=self.resolution,
            meters_ahead=self.meters_ahead,
            meters_behind=self.meters_behind,
            meters_left=self.meters_left,
            meters_right=self.meters_right,
            seconds_of_history=self.seconds_of_history,
        )
        if rc.image_size[0] != self.image_size:
            raise ValueError(
                f"raster.image_size={self.image_size} gives {rc.image_size[0]} rows at "
                f"resolution {self.resolution}; choose a size that divides the field of view"
            )
        return rc

