"""Raster cache: the five base layers of every sample of a split as uint8 memory-mapped shards.

Layout of a cache folder::

    plan.json                 what is being built: format, raster config, dataroot (its path and its identity,
                              ``data.nuscenes_io.dataroot_identity``), version, split, tokens, shard size
                              (written first; a rerun with other settings is refused)
    index.npz                 the split's SampleIndex (data.index), so training needs no devkit
    shards/shard_00000.npy    [n, 5, H, W, 3] uint8, layers in data.raster.BASE_LAYERS order
    shards/shard_00000.json   its sidecar: rows, bytes, sha256 (present = the shard is complete)
    manifest.json             written last, when every shard is complete: the plan + shard list + checksums

Every file is written to a temporary name and renamed, so an interrupted build leaves no complete-looking
shard; a rerun verifies the finished shards and renders only the missing ones (resumable). Shards are split
across ``workers`` local processes and across torchrun ranks (``RANK``/``WORLD_SIZE``: shard ``i`` belongs to
rank ``i % world_size``); whichever process completes the last shard writes the manifest.

``open_cache`` refuses a cache whose manifest disagrees with the requested config/version/split, one made from
another dataroot (same version and split from another world: the identities differ; a copy of the same
dataroot elsewhere is accepted), or one whose shards are missing, truncated or (``verify="full"``) fail their
sha256, and says in one line what to run (``parallelnet rasterize --verify`` runs the full check).
"""

from data.cache.build import build_cache, write_shard
from data.cache.store import CACHE_FORMAT, CacheError, RasterCache, geometry_flags, open_cache, verify_shards

__all__ = ["CACHE_FORMAT", "CacheError", "RasterCache", "build_cache", "geometry_flags", "open_cache",
           "verify_shards", "write_shard"]
