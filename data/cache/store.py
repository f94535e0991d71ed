"""Reading a raster cache (the layout is in ``data.cache``): the manifest checks of ``open_cache``, the
shard checks of ``verify_shards``, and the one-line hints naming the command that fixes a cache."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data.raster import RasterConfig

CACHE_FORMAT = "parallelnet-raster-cache/2"  # /2: the plan records the dataroot's identity


class CacheError(ValueError):
    """A cache that cannot be used as asked (missing, incomplete, mismatched, from another dataroot or
    corrupt); the message is one line and names the fix."""


def geometry_flags(config: RasterConfig | dict[str, Any] | None) -> str:
    """The ``parallelnet rasterize`` flags that reproduce ``config`` (``""`` for the default ``paper``
    preset; ``--config RUN_CONFIG`` where the field of view or lane drawing is not the devkit's)."""
    from data.raster import RASTER_PRESETS

    if config is None:
        return ""
    c = RasterConfig.from_dict(normal_config(config)) if isinstance(config, dict) else config
    for name, preset in RASTER_PRESETS.items():
        if c == preset:
            return "" if name == "paper" else f" --preset {name}"
    d = RasterConfig()
    view = (
        "meters_ahead",
        "meters_behind",
        "meters_left",
        "meters_right",
        "lane_radius",
        "lane_discretization",
        "lane_thickness",
    )
    if any(getattr(c, k) != getattr(d, k) for k in view):
        return " --config RUN_CONFIG.toml"
    flags = f" --image-size {c.image_size[0]}"
    if c.seconds_of_history:
        flags += f" --seconds-of-history {c.seconds_of_history:g}"
    if c.engine != d.engine:
        flags += f" --engine {c.engine}"
    return flags


def rebuild_hint(path: Path, plan: dict[str, Any] | None = None, force: bool = False) -> str:
    """The command that (re)builds ``path`` with ``plan``'s dataroot, version, split and geometry."""
    plan = plan or {}
    flags = geometry_flags(plan.get("config")) + (" --force" if force else "")
    return (
        f"`parallelnet rasterize --dataroot {plan.get('dataroot') or 'D'} --version "
        f"{plan.get('version') or 'V'} --split {plan.get('split') or 'S'}{flags} --out {path}`"
    )


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def normal_config(config: Any) -> Any:
    """A stored raster config with the fields added since it was written at their defaults (caches from
    before ``RasterConfig.engine`` existed were drawn by the ``direct`` engine)."""
    if isinstance(config, dict):
        try:
            return RasterConfig.from_dict(config).to_dict()
        except (TypeError, ValueError):
            return config
    return config


def plan_key(plan: dict[str, Any]) -> dict[str, Any]:
    """The fields that decide whether two builds produce the same cache."""
    fields = ("format", "config", "dataroot", "dataroot_sha256", "version", "split", "shard_size", "tokens")
    key = {k: plan.get(k) for k in fields}
    key["config"] = normal_config(key["config"])
    return key


def shard_name(i: int) -> str:
    return f"shard_{i:05d}"


# ----------------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------------
@dataclass
class ShardRecord:
    file: str
    start: int
    count: int
    bytes: int
    sha256: str


class RasterCache:
    """A verified cache (use ``open_cache``). Pickles cheaply: memory maps reopen lazily in each process."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self.config = RasterConfig.from_dict(manifest["config"])
        self.tokens: list[str] = manifest["tokens"]
        self.layers: tuple[str, ...] = tuple(manifest["layers"])
        self.shard_size = int(manifest["shard_size"])
        self._shards = [ShardRecord(**s) for s in manifest["shards"]]
        self._row_of = {t: i for i, t in enumerate(self.tokens)}
        self._maps: dict[int, np.ndarray] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_maps"] = {}
        return state

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    def rows_for(self, tokens: list[str]) -> np.ndarray:
        """Cache rows of ``"<instance>_<sample>"`` tokens; raises ``CacheError`` naming missing ones."""
        missing = [t for t in tokens if t not in self._row_of]
        if missing:
            raise CacheError(
                f"{len(missing)} of {len(tokens)} samples are not in the cache {self.path} (split "
                f"{self.manifest['split']!r}), e.g. {missing[0]!r}; rasterize the split you train on: "
                f"{rebuild_hint(self.path.parent / 'NEW_CACHE', {**self.manifest, 'split': None})}"
            )
        return np.array([self._row_of[t] for t in tokens], dtype=np.int64)

    def _shard_array(self, s: int) -> np.ndarray:
        arr = self._maps.get(s)
        if arr is None:
            arr = np.load(self.path / "shards" / self._shards[s].file, mmap_mode="r")
            self._maps[s] = arr
        return arr

    def base_stack(self, row: int, layers: tuple[str, ...] | None = None) -> np.ndarray:
        """Base layers of cache row ``row``: [n_layers, H, W, 3] uint8 (all ``BASE_LAYERS`` by default)."""
        s, r = divmod(int(row), self.shard_size)
        arr = self._shard_array(s)
        if layers is None:
            return np.asarray(arr[r])
        return np.stack([arr[r, self.layers.index(n)] for n in layers])

    def base_layers(self, row: int, layers: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """``{name: (H, W, 3) uint8}`` for cache row ``row``."""
        names = layers or self.layers
        stack = self.base_stack(row, tuple(names))
        return dict(zip(names, stack, strict=True))


def open_cache(
    path: str | Path,
    *,
    config: RasterConfig | None = None,
    dataroot: str | Path | None = None,
    version: str | None = None,
    split: str | None = None,
    verify: str = "full",
) -> RasterCache:
    """Open and check a cache.

    :param path: the cache folder (``--out`` of ``parallelnet rasterize``, ``<--cache>/<split>``).
    :param config, version, split: when given, must equal what the cache was made with.
    :param dataroot: when given, the cache must have been made from this dataroot's data: its identity
        (``data.nuscenes_io.dataroot_identity``) must equal the one the cache recorded. The path may differ
        (a copy of the same dataroot is the same data).
    :param verify: ``"full"`` (sizes, headers and the sha256 of every shard: reads the whole cache),
        ``"size"`` (sizes and headers only) or ``"none"``.
    :raises CacheError: missing/incomplete/mismatched/foreign/corrupt; one line naming the command that
        fixes it.
    """
    path = Path(path)
    if verify not in ("full", "size", "none"):
        raise ValueError(f"verify must be 'full', 'size' or 'none', got {verify!r}")
    asked = {
        "dataroot": str(Path(dataroot).resolve()) if dataroot is not None else None,
        "version": version,
        "split": split,
        "config": config,
    }
    manifest = _read_manifest(path, asked)
    wanted: dict[str, Any] = {}
    if config is not None:
        wanted["config"] = config.to_dict()
    if version is not None:
        wanted["version"] = version
    if split is not None:
        wanted["split"] = split
    diffs = _differences(manifest, wanted)
    if diffs:
        raise CacheError(
            f"the cache {path} was made with other settings ({'; '.join(diffs)}); rasterize to another "
            f"folder, or rebuild this one: {rebuild_hint(path, {**manifest, **_given(asked)}, force=True)}"
        )
    if dataroot is not None:
        _check_dataroot(path, manifest, dataroot, asked)
    cache = RasterCache(path, manifest)
    if verify != "none":
        verify_shards(cache, full=(verify == "full"))
    return cache


def _read_manifest(path: Path, asked: dict[str, Any]) -> dict[str, Any]:
    """The manifest of a complete cache of this format, or ``CacheError`` naming the command that fixes it."""
    mpath = path / "manifest.json"
    if not mpath.is_file():
        plan_path = path / "plan.json"
        if plan_path.is_file():
            plan = read_json(plan_path, path, asked)
            done = len(list((path / "shards").glob("shard_*.json")))
            raise CacheError(
                f"the cache {path} is incomplete ({done} of {plan.get('num_shards', '?')} shards done); "
                f"rerun {rebuild_hint(path, plan)} to finish it"
            )
        raise CacheError(
            f"no raster cache at {path} (no manifest.json); create it with {rebuild_hint(path, asked)}"
        )
    manifest = read_json(mpath, path, asked)
    if manifest.get("format") != CACHE_FORMAT:
        raise CacheError(
            f"{path} has cache format {manifest.get('format')!r}, expected {CACHE_FORMAT!r}; "
            f"rebuild it with {rebuild_hint(path, {**manifest, **_given(asked)}, force=True)}"
        )
    return manifest


def _differences(manifest: dict[str, Any], wanted: dict[str, Any]) -> list[str]:
    """What the cache was made with that differs from ``wanted`` (one phrase each)."""
    have = {**manifest, "config": normal_config(manifest.get("config"))}
    diffs = []
    for k, v in wanted.items():
        if k == "config" and isinstance(have["config"], dict):
            diffs += [
                f"raster {f}: cache has {have['config'].get(f)!r}, requested {x!r}"
                for f, x in v.items()
                if have["config"].get(f) != x
            ]
        elif have.get(k) != v:
            diffs.append(f"{k}: cache has {have.get(k)!r}, requested {v!r}")
    return diffs


def _given(asked: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in asked.items() if v is not None}


def read_json(file: Path, cache_dir: Path, asked: dict[str, Any]) -> dict[str, Any]:
    try:
        data = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CacheError(
            f"{file} is not valid JSON ({exc}); rebuild the cache: "
            f"{rebuild_hint(cache_dir, asked, force=True)}"
        ) from None
    if not isinstance(data, dict):
        raise CacheError(
            f"{file} is not a cache manifest; rebuild: {rebuild_hint(cache_dir, asked, force=True)}"
        )
    return data


def _check_dataroot(
    path: Path, manifest: dict[str, Any], dataroot: str | Path, asked: dict[str, Any]
) -> None:
    """Refuse a cache that was not made from ``dataroot``'s data (compares identities, not paths)."""
    from data.nuscenes_io import DatarootError, dataroot_identity

    version = manifest.get("version")
    try:
        ident = dataroot_identity(dataroot, str(version))
    except DatarootError as exc:
        raise CacheError(
            f"cannot check that the cache {path} belongs to the dataroot {dataroot}: {exc}"
        ) from None
    recorded = manifest.get("dataroot_sha256")
    if ident != recorded:
        raise CacheError(
            f"the cache {path} was made from other data ({manifest.get('dataroot')}, tables sha256 "
            f"{str(recorded)[:12]}) than the dataroot {Path(dataroot).resolve()} ({ident[:12]}), though the "
            f"version and split are the same; rasterize this dataroot into another folder, or rebuild this "
            f"one: {rebuild_hint(path, {**manifest, **_given(asked)}, force=True)}"
        )


def check_shard(path: Path, shard: ShardRecord, shape: tuple[int, ...], full: bool) -> str | None:
    """None when the shard file is sound, else what is wrong with it."""
    if not path.is_file():
        return "missing"
    size = path.stat().st_size
    if size != shard.bytes:
        return f"{size} bytes, expected {shard.bytes} (truncated or overwritten)"
    try:
        arr = np.load(path, mmap_mode="r")
    except Exception as exc:  # a damaged .npy header
        return f"unreadable ({exc})"
    if arr.shape != shape or arr.dtype != np.uint8:
        return f"shape {arr.shape} {arr.dtype}, expected {shape} uint8"
    if full and sha256_file(path) != shard.sha256:
        return "checksum mismatch (corrupt)"
    return None


def verify_shards(cache: RasterCache, full: bool = True) -> None:
    """Check every shard's size, header and (``full``) sha256; raises ``CacheError`` naming bad shards."""
    h, w = cache.image_size
    bad = []
    for s in cache._shards:
        problem = check_shard(cache.path / "shards" / s.file, s, (s.count, len(cache.layers), h, w, 3), full)
        if problem:
            bad.append(f"{s.file}: {problem}")
    if bad:
        raise CacheError(
            f"the cache {cache.path} has damaged shards ({'; '.join(bad[:5])}"
            f"{' ...' if len(bad) > 5 else ''}); rerun {rebuild_hint(cache.path, cache.manifest)} "
            f"(it re-renders only the damaged shards)"
        )
