"""``LayerRasterizer``: the orchestration of the five base layers for batches of (instance, sample) pairs.

The drawing of each concern lives in its own module and is mixed in: ``static`` (drivable, ped_crossing,
walkway), ``lanes``, ``agents``, ``canvas`` (the canvas engines) and ``windows`` (rotations and windowed
warps). This module holds the state they share (prepared maps, canvases, scratch buffers, the geometry)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from data.raster.agents import AgentLayers
from data.raster.annotations import AnnotationTable
from data.raster.canvas import STATIC_BITS, CanvasCache, CanvasLayers, MapCanvas
from data.raster.config import (
    BASE_LAYERS,
    CANVAS_STATIC,
    LOCATIONS,
    STATIC_COLORS,
    RasterConfig,
    compose_branches,
)
from data.raster.lanes import LaneLayers
from data.raster.map_tables import STATIC_ORDER, MapTables, WorldTables
from data.raster.static import StaticLayers
from data.raster.windows import Warping


class _Scratch(threading.local):
    """Per-thread drawing buffers, reused from sample to sample (kept all zero between uses): a fresh
    P x P x 3 canvas per layer and sample costs a memset and, where the allocator maps new pages, page
    faults, for a canvas mostly left empty."""

    def __init__(self) -> None:
        self.buffers: dict[str, np.ndarray] = {}

    def get(self, key: str, shape: tuple[int, ...]) -> np.ndarray:
        """A zeroed uint8 buffer of ``shape`` (a view of a larger one when ``shape[0]`` varies)."""
        buf = self.buffers.get(key)
        if buf is None or buf.shape[1:] != shape[1:] or buf.shape[0] < shape[0]:
            buf = self.buffers[key] = np.zeros(shape, np.uint8)
        return buf[: shape[0]]


# ----------------------------------------------------------------------------------------------------
# the rasterizer
# ----------------------------------------------------------------------------------------------------
class LayerRasterizer(StaticLayers, LaneLayers, AgentLayers, CanvasLayers, Warping):
    """Renders the five base layers (and composites) for ``(instance, sample)`` pairs.

    :param dataroot: nuScenes dataroot (real nuScenes or an embedded world).
    :param version: e.g. ``v1.0-mini``, ``v1.0-trainval``.
    :param config: raster geometry; ``None`` means the devkit's default (``RasterConfig()``, 500 x 500).

    The devkit is opened once (through ``data.nuscenes_io.open_nuscenes``) to build compact annotation
    tables; maps are prepared lazily, the first time a sample on them is drawn. The object pickles without
    any devkit object (prepared maps travel along; unprepared ones are prepared in the worker).
    """

    def __init__(
        self,
        dataroot: str | Path,
        version: str,
        config: RasterConfig | None = None,
        *,
        annotations: AnnotationTable | None = None,
        canvas_memory_mb: float = 256.0,
    ) -> None:
        self.dataroot = str(dataroot)
        self.version = version
        self.config = config if config is not None else RasterConfig()
        if annotations is None:
            from data.nuscenes_io import open_nuscenes

            nusc, _ = open_nuscenes(dataroot, version)
            annotations = AnnotationTable.from_nuscenes(nusc)
        self.annotations = annotations
        self._maps: dict[str, MapTables] = {}
        self._world: WorldTables | None = None  # the prepared maps concatenated (rebuilt as maps are added)
        self.canvas_memory_mb = float(canvas_memory_mb)
        self._canvases: dict[str, MapCanvas] = {}
        self._canvas_cache = CanvasCache(int(self.canvas_memory_mb * 2**20))
        self._lock = threading.Lock()
        self._scratch = _Scratch()
        self._setup_geometry()

    # --- pickling: no lock, no cached geometry ----------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for key in ("_lock", "_canvases", "_canvas_cache", "_scratch", "_world"):  # rebuilt where unpickled
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._canvases = {}
        self._canvas_cache = CanvasCache(int(self.canvas_memory_mb * 2**20))
        self._scratch = _Scratch()
        self._world = None

    def _setup_geometry(self) -> None:
        c = self.config
        self._P = c.side_pixels
        rows, cols = c.crop
        self._H, self._W = c.image_size
        self._row0, self._col0 = rows.start, cols.start
        # static layers: the unflipped canvas rows [P - H, P) become output rows H-1 .. 0
        self._mask_row0 = self._P - rows.stop
        self._mask_scale = self._P / c.side_meters  # devkit: canvas_size / patch size
        self._half = c.side_meters / 2.0
        self._static_luts = {}
        for name, bit in STATIC_BITS.items():
            lut = np.zeros((256, 1, 3), np.uint8)
            lut[(np.arange(256) & bit) > 0, 0] = STATIC_COLORS[name]
            self._static_luts[name] = lut
        # output pixel (col, row) -> static-layer patch frame metres (before rotation), homogeneous 3 x 3
        s = self._mask_scale
        row_off = (self._H - 1 + self._mask_row0) / s - self._half
        self._out_to_patch = np.array(
            [[1 / s, 0, self._col0 / s - self._half], [0, -1 / s, row_off], [0, 0, 1]]
        )

    def map_tables(self, map_name: str) -> MapTables:
        """The prepared tables of ``map_name`` (built on first use)."""
        tables = self._maps.get(map_name)
        if tables is None:
            with self._lock:
                tables = self._maps.get(map_name)
                if tables is None:
                    if map_name not in LOCATIONS:
                        raise ValueError(f"unknown map {map_name!r}; nuScenes maps are {LOCATIONS}")
                    from data.nuscenes_io import open_map  # the devkit, imported when a map is first drawn

                    tables = MapTables.from_map_api(
                        open_map(self.dataroot, map_name), self.config.lane_discretization
                    )
                    self._maps[map_name] = tables
        return tables

    def _world_tables(self, map_names: set[str]) -> WorldTables:
        """Every prepared map's tables concatenated, ``map_names`` among them (prepared on first use)."""
        for name in sorted(map_names):
            self.map_tables(name)
        world = self._world
        if world is None or not map_names <= set(world.names):
            with self._lock:
                world = self._world
                if world is None or not map_names <= set(world.names):
                    world = self._world = WorldTables.of(list(self._maps.values()))
        return world

    def map_canvas(self, map_name: str) -> MapCanvas:
        """The tiled canvas of ``map_name`` at this rasterizer's resolution (tiles drawn on first use)."""
        canvas = self._canvases.get(map_name)
        if canvas is None:
            tables = self.map_tables(map_name)
            with self._lock:
                canvas = self._canvases.get(map_name)
                if canvas is None:
                    canvas = MapCanvas(
                        tables, self.config.resolution, self.config.lane_thickness, supersample=2
                    )
                    self._canvases[map_name] = canvas
        return canvas

    @property
    def canvas_bytes(self) -> int:
        """Bytes of canvas tiles held by this process (at most ``canvas_memory_mb``)."""
        return self._canvas_cache.bytes

    # --- public API ---------------------------------------------------------------------------------
    @property
    def image_size(self) -> tuple[int, int]:
        return self._H, self._W

    def base_layers(
        self, instance: str, sample: str, timings: dict[str, float] | None = None
    ) -> dict[str, np.ndarray]:
        """The five base layers of one agent at one sample (``base_layers_batch`` of one pair).

        :param timings: if given, the CPU seconds of each part are added to it (see ``base_layers_batch``).
        :return: ``{name: (H, W, 3) uint8}`` for every name in ``BASE_LAYERS``.
        """
        return self.base_layers_batch([(instance, sample)], timings)[0]

    def base_layers_batch(
        self,
        pairs: list[tuple[str, str]] | tuple[tuple[str, str], ...],
        timings: dict[str, float] | None = None,
    ) -> list[dict[str, np.ndarray]]:
        """The five base layers of several ``(instance, sample)`` pairs, the same pixels as one at a time.

        The array work (culling, transforms, clipping, colours, windows) runs once for the whole batch,
        whatever maps it spans, the drawing call by call per sample: a batch of 16 costs much less per
        sample than 16 calls.
        A sample's five images are views of one [5, H, W, 3] array.

        :param timings: if given, the CPU seconds of each part over the batch are added to it, keyed
            ``lane`` (``canvas`` for the canvas engines' map layers), ``static`` (the drawn static layers),
            ``agents`` (what ``parallelnet bench raster`` reports as the per-layer breakdown).
        :return: per pair, ``{name: (H, W, 3) uint8}`` for every name in ``BASE_LAYERS``.
        """
        H, W = self._H, self._W
        # one array per sample (a size the allocator recycles from batch to batch, unlike one batch block)
        stacks = [np.empty((len(BASE_LAYERS), H, W, 3), np.uint8) for _ in pairs]
        self._render(pairs, stacks, timings)
        return [{name: stack[k] for k, name in enumerate(BASE_LAYERS)} for stack in stacks]

    def base_stack(self, instance: str, sample: str) -> np.ndarray:
        """The base layers stacked in ``BASE_LAYERS`` order: [5, H, W, 3] uint8 (the cache's layout)."""
        return self.base_stacks([(instance, sample)])[0]

    def base_stacks(
        self,
        pairs: list[tuple[str, str]] | tuple[tuple[str, str], ...],
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """``base_stack`` of several pairs, rendered as one batch (see ``base_layers_batch``).

        :param out: a [B, 5, H, W, 3] uint8 array to render into (e.g. a slice of a cache shard), or None.
        :return: ``out`` (a new array if None), layers in ``BASE_LAYERS`` order.
        """
        shape = (len(pairs), len(BASE_LAYERS), self._H, self._W, 3)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8:
            raise ValueError(
                f"base_stacks(out=...) needs a uint8 array of shape {shape}, got {out.dtype} {out.shape}"
            )
        self._render(pairs, list(out), None)
        return out

    def _render(
        self,
        pairs: list[tuple[str, str]] | tuple[tuple[str, str], ...],
        stacks: list[np.ndarray],
        timings: dict[str, float] | None,
    ) -> None:
        """Render every pair's five base layers into ``stacks[b]`` ([5, H, W, 3] uint8, C-contiguous; every
        pixel is written), the array work batched over the whole batch (``direct``: every map at once, through
        ``WorldTables``; the canvas engines: per map), the drawing per sample."""
        clock = time.process_time if timings is not None else None
        t0 = clock() if clock else 0.0

        def lap(key: str) -> None:
            nonlocal t0
            if clock is not None and timings is not None:
                now = clock()
                timings[key] = timings.get(key, 0.0) + now - t0
                t0 = now

        shape = (len(BASE_LAYERS), self._H, self._W, 3)
        if len(stacks) != len(pairs) or any(
            a.shape != shape or a.dtype != np.uint8 or not a.flags.c_contiguous for a in stacks
        ):  # OpenCV would write a non-contiguous destination into a new array of its own, silently
            raise ValueError(f"_render needs one C-contiguous uint8 {shape} array per pair")
        t = self.annotations
        anns = np.array([t.annotation_id(inst, samp) for inst, samp in pairs], np.int64)
        samples = np.array([t.sample_id(samp) for _, samp in pairs], np.int64)
        if not len(pairs):
            return
        poses = np.concatenate([t.xy[anns], t.yaw[anns, None]], axis=1).reshape(-1, 3)  # [B, 3] x, y, yaw
        rots = np.stack([self._rotation(float(yaw)) for yaw in poses[:, 2]]).reshape(-1, 2, 3)
        if self.config.engine == "direct":  # one pass of array work over the batch, whatever its maps
            self._render_direct(anns, samples, poses, rots, stacks, lap)
        else:
            self._render_from_canvas(samples, poses, rots, stacks, lap)
        self._agent_layers(anns, samples, rots, [st[BASE_LAYERS.index("agents")] for st in stacks])
        lap("agents")

    def _render_direct(self, anns: np.ndarray, samples: np.ndarray, poses: np.ndarray, rots: np.ndarray,
                       stacks: list[np.ndarray], lap: Callable[[str], None]) -> None:
        """The lane and static layers of the ``direct`` engine, every map at once (``WorldTables``)."""
        slot = {name: k for k, name in enumerate(BASE_LAYERS)}
        drawn = tuple(n for n in STATIC_ORDER if n not in CANVAS_STATIC[self.config.engine])
        map_of = [self.annotations.sample_map[s] for s in samples.tolist()]
        world = self._world_tables(set(map_of))
        maps = np.array([world.names.index(n) for n in map_of], np.int64)
        self._lane_layers(world.lanes, poses, rots, [st[slot["lane"]] for st in stacks], maps)
        lap("lane")
        dst = {n: [st[slot[n]] for st in stacks] for n in drawn}
        self._static_layers(world, poses, drawn, dst, maps)
        lap("static")

    def _render_from_canvas(self, samples: np.ndarray, poses: np.ndarray, rots: np.ndarray,
                            stacks: list[np.ndarray], lap: Callable[[str], None]) -> None:
        """The lane and static layers of the canvas engines, map by map: the layers the engine reads from
        its map canvas (``CANVAS_STATIC``) cut out of it, the others drawn."""
        slot = {name: k for k, name in enumerate(BASE_LAYERS)}
        from_canvas = CANVAS_STATIC[self.config.engine]
        drawn = tuple(n for n in STATIC_ORDER if n not in from_canvas)
        groups: dict[str, list[int]] = {}
        for i, s in enumerate(samples.tolist()):
            groups.setdefault(self.annotations.sample_map[s], []).append(i)
        for map_name, members in groups.items():
            tables = self.map_tables(map_name)
            idx = np.asarray(members, np.int64)
            canvas = self.map_canvas(tables.name)
            for i in members:
                x, y, yaw = poses[i]
                for name, img in self._canvas_layers(canvas, x, y, float(yaw), rots[i], from_canvas).items():
                    stacks[i][slot[name]] = img
            lap("canvas")
            if drawn:
                dst = {n: [stacks[i][slot[n]] for i in members] for n in drawn}
                self._static_layers(tables, poses[idx], drawn, dst)
                lap("static")

    def branch_images(self, instance: str, sample: str, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Images for the branches named ``names`` (base names or ``a+b[+c]`` composites).

        :return: [n_branches, 3, H, W] uint8, channels RGB.
        """
        return compose_branches(self.base_layers(instance, sample), names)
