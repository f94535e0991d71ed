"""``PredictionDataset``: index rows -> branch images + kinematic state + 6 s target.

Images come either from a ``LayerRasterizer`` (rendered on the fly, in DataLoader workers) or from a raster
cache (``data.cache``, memory-mapped). Neither path holds the devkit's ``NuScenes`` object: the index is a
file of arrays, the rasterizer carries compact tables, the cache is ``np.memmap`` views opened lazily in
each worker. Works with ``DataLoader(num_workers > 0)`` and ``DistributedSampler`` (a plain map-style
dataset with a fixed length); the default collate stacks every field.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from data.cache import CacheError, RasterCache, open_cache
from data.index import HISTORY_BRANCH, SampleIndex, build_index
from data.raster import BASE_LAYERS, LayerRasterizer, RasterConfig, compose_branches, parse_layer_name


@dataclass
class DataConfig:
    """Where the samples come from (the ``[data]`` table of a run config; see :func:`build_dataset`)."""

    dataroot: str = "worlds/small"
    version: str = "v1.0-trainval"
    train_split: str = ""  # "" -> data.nuscenes_io.default_splits(version)[0]
    val_split: str = ""  # "" -> selection_split(version) (train_val), else the reported split (mini_val)
    cache: str = ""  # raster cache folder ("" -> rasterize on the fly)
    num_workers: int = 0
    max_train_samples: int = 0  # 0 = all
    max_val_samples: int = 0  # 0 = all

    def validate(self) -> None:
        """Check the counts (``ValueError`` naming the key and the fix)."""
        for key in ("num_workers", "max_train_samples", "max_val_samples"):
            if getattr(self, key) < 0:
                raise ValueError(f"data.{key}={getattr(self, key)} must be >= 0 (0 = "
                                 + ("load in this process)" if key == "num_workers" else "all samples)"))

    def splits(self) -> tuple[str, str]:
        """(train split, validation split): ``train_split`` / ``val_split``, else the version's train split
        and its selection split (``train_val``) or, without one (``v1.0-mini``), its reported split."""
        from data.nuscenes_io import default_splits, selection_split  # the devkit: not in loader workers

        train, reported = default_splits(self.version)
        return self.train_split or train, self.val_split or selection_split(self.version) or reported

    def selects_on_reported_split(self) -> bool:
        """Whether the validation split is the one results are reported on (``val``, ``mini_val``)."""
        from data.nuscenes_io import default_splits

        return self.splits()[1] == default_splits(self.version)[1]


class PredictionDataset(Dataset):
    """One item per index row.

    :param index: the split's ``SampleIndex``.
    :param branch_names: branch layer names (``"drivable+lane"``, ``"agents"``, ...), one image each.
    :param rasterizer: render images on the fly, or
    :param cache: read them from a raster cache (a ``RasterCache`` or its folder, checked on open).

    Item (a dict):
      ``images`` uint8 [n_branches, 3, H, W]; ``state`` float32 [3] (speed, acceleration, heading change
      rate; 0 where unknown); ``state_valid`` bool [3]; ``target`` float32 [12, 2] (agent frame);
      ``instance_token``, ``sample_token`` str; ``translation`` float64 [2]; ``rotation`` float64 [4]
      (w, x, y, z), the pose that maps agent-frame predictions back to global coordinates.
    """

    def __init__(
        self,
        index: SampleIndex,
        branch_names: list[str],
        rasterizer: LayerRasterizer | None = None,
        cache: RasterCache | str | Path | None = None,
        history: bool | None = None,
    ) -> None:
        if (rasterizer is None) == (cache is None):
            raise ValueError(
                "PredictionDataset needs exactly one image source: rasterizer=LayerRasterizer(...) "
                "or cache=<folder written by `parallelnet rasterize`>"
            )
        if not branch_names:
            raise ValueError(
                "branch_names is empty; e.g. ['drivable+lane', 'lane+agents', 'drivable', 'agents']"
            )
        self.history = HISTORY_BRANCH in branch_names if history is None else history
        self.branch_names = [n for n in branch_names if n != HISTORY_BRANCH]  # the ones with an image
        parts = [parse_layer_name(n) for n in self.branch_names]  # raises on unknown names
        self._needed = tuple(dict.fromkeys(p for ps in parts for p in ps))
        self.index = index
        self.rasterizer = rasterizer
        self._stack_buffer: np.ndarray | None = None  # per process, see images_batch
        self.cache: RasterCache | None = None
        self._rows: np.ndarray | None = None
        if cache is not None:
            if not isinstance(cache, RasterCache):
                cache = open_cache(cache, version=index.meta.get("version"))
            elif index.meta.get("version") and cache.manifest.get("version") != index.meta.get("version"):
                raise CacheError(
                    f"the cache {cache.path} is for version {cache.manifest.get('version')!r} but "
                    f"the index is for {index.meta.get('version')!r}; use the matching cache"
                )
            self.cache = cache
            self._rows = cache.rows_for(index.tokens)
        self._targets = torch.from_numpy(np.ascontiguousarray(index.future, dtype=np.float32))
        self._state = torch.from_numpy(np.ascontiguousarray(index.state, dtype=np.float32))
        if self.history:
            self._state = torch.cat([self._state, history_vector(index)], dim=1)
        self._valid = torch.from_numpy(np.ascontiguousarray(index.state_valid, dtype=bool))
        self._trans = torch.from_numpy(np.ascontiguousarray(index.translation, dtype=np.float64))
        self._rot = torch.from_numpy(np.ascontiguousarray(index.rotation, dtype=np.float64))

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the images."""
        src = self.cache if self.cache is not None else self.rasterizer
        assert src is not None
        return src.image_size

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_stack_buffer": None}  # a worker makes its own

    def __len__(self) -> int:
        return len(self.index)

    def images(self, i: int) -> np.ndarray:
        """Branch images of row ``i``: [n_branches, 3, H, W] uint8."""
        return self.images_batch([i])[0]

    def images_batch(self, rows: list[int]) -> list[np.ndarray]:
        """Branch images of several rows, each [n_branches, 3, H, W] uint8; on the fly they are rendered
        as one batch (``LayerRasterizer.base_stacks``: the same pixels, less time per sample)."""
        if not self.branch_names:  # only the history branch: nothing to draw
            return [np.zeros((0, 3, *self.image_size), np.uint8) for _ in rows]
        if self.cache is not None:
            assert self._rows is not None
            return [
                compose_branches(self.cache.base_layers(int(self._rows[i]), self._needed), self.branch_names)
                for i in rows
            ]
        assert self.rasterizer is not None
        pairs = [(str(self.index.instance_tokens[i]), str(self.index.sample_tokens[i])) for i in rows]
        # render into a buffer reused from batch to batch (fresh memory costs page faults on every batch);
        # the branch images composed from it are new arrays, so nothing of the buffer escapes
        h, w = self.rasterizer.image_size
        shape = (len(BASE_LAYERS), h, w, 3)
        if (
            self._stack_buffer is None
            or len(self._stack_buffer) < len(pairs)
            or self._stack_buffer.shape[1:] != shape
        ):
            self._stack_buffer = np.empty((len(pairs), *shape), np.uint8)
        stacks = self.rasterizer.base_stacks(pairs, out=self._stack_buffer[: len(pairs)])
        slot = {n: k for k, n in enumerate(BASE_LAYERS)}
        return [
            compose_branches({n: stack[slot[n]] for n in self._needed}, self.branch_names) for stack in stacks
        ]

    def _row(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for a dataset of {len(self)} samples")
        return int(i) % len(self)

    def _item(self, i: int, images: np.ndarray) -> dict[str, Any]:
        return {
            "images": torch.from_numpy(images),
            "state": self._state[i],
            "state_valid": self._valid[i],
            "target": self._targets[i],
            "instance_token": str(self.index.instance_tokens[i]),
            "sample_token": str(self.index.sample_tokens[i]),
            "translation": self._trans[i],
            "rotation": self._rot[i],
        }

    def __getitem__(self, i: int) -> dict[str, Any]:
        i = self._row(i)
        return self._item(i, self.images(i))

    def __getitems__(self, indices: list[int]) -> list[dict[str, Any]]:
        """The items of ``indices`` (what a ``DataLoader`` with a batch size fetches): images rendered as
        one batch, items equal to ``[self[i] for i in indices]``."""
        rows = [self._row(i) for i in indices]
        return [self._item(i, img) for i, img in zip(rows, self.images_batch(rows), strict=True)]


def history_vector(index: SampleIndex) -> torch.Tensor:
    """[N, 4 x HISTORY_STEPS] float32: each row's past (x, y, relative heading, valid), newest first.

    :raises ValueError: an index written before the past was stored (rebuild it, or its cache)."""
    if not index.meta.get("past", True):
        raise ValueError("this sample index was built before the agents' past was stored; rebuild it (a "
                         "cache: `parallelnet rasterize ... --force`) to use the history branch or "
                         "model.state_history")
    assert index.past is not None and index.past_valid is not None
    past = np.concatenate([index.past, index.past_valid[..., None].astype(np.float32)], axis=-1)
    return torch.from_numpy(np.ascontiguousarray(past.reshape(len(index), -1), dtype=np.float32))


# ------------------------------------------------------------------------------------ building, batching
def build_dataset(
    data: DataConfig,
    raster: RasterConfig,
    branch_layers: list[str],
    split: str,
    dataroot: str | Path | None = None,
    version: str | None = None,
    max_samples: int = 0,
    history: bool | None = None,
) -> Dataset:
    """The ``PredictionDataset`` of ``split`` for ``branch_layers`` at the geometry ``raster``.

    With ``data.cache`` set, reads ``<cache>/<split>`` (written by ``parallelnet rasterize --out``; its
    raster settings must match ``raster``), else rasterizes on the fly in the loader workers. ``dataroot``
    and ``version`` default to ``data``'s; ``max_samples`` > 0 keeps the first rows (a ``Subset``);
    ``history``: the agent's past in ``state`` (``PredictionDataset``).
    """
    dataroot = str(dataroot or data.dataroot)
    version = version or data.version
    layers = list(branch_layers)
    if data.cache:  # one cache folder per split, as `parallelnet rasterize --out CACHE/<split>` writes
        folder = Path(data.cache) / split
        # the cache must hold this dataroot's data (its identity, not its path)
        cache = open_cache(
            folder, config=raster, dataroot=dataroot, version=version, split=split, verify="size"
        )
        ds: Dataset = PredictionDataset(SampleIndex.load(folder / "index.npz"), layers, cache=cache,
                                        history=history)
    else:
        index = build_index(dataroot, version, split)
        ds = PredictionDataset(index, layers, rasterizer=LayerRasterizer(dataroot, version, raster),
                               history=history)
    if max_samples and max_samples < len(ds):
        ds = torch.utils.data.Subset(ds, list(range(max_samples)))
    return ds


def dataset_futures(dataset: Dataset) -> np.ndarray:
    """All ground-truth futures [N, 12, 2] of a dataset (from its sample index when it has one)."""
    base, rows = dataset, None
    if isinstance(dataset, torch.utils.data.Subset):
        base, rows = dataset.dataset, np.asarray(dataset.indices)
    if isinstance(base, PredictionDataset):
        future = np.asarray(base.index.future, dtype=np.float32)
        return future[rows] if rows is not None else future
    return np.stack([np.asarray(dataset[i]["target"], dtype=np.float32) for i in range(len(dataset))])


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int) -> list[list[int]]:
    """The shuffled batches of one epoch: a function of (n, batch_size, seed, epoch) only. A last batch of
    a single sample is joined to the one before (BatchNorm cannot train on one sample)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(epoch))
    perm = torch.randperm(n, generator=g).tolist()
    batches = [perm[i : i + batch_size] for i in range(0, n, batch_size)]
    if len(batches) > 1 and len(batches[-1]) == 1:
        batches[-2].extend(batches.pop())
    return batches


def ordered_batches(n: int, batch_size: int) -> list[list[int]]:
    """Rows ``0..n-1`` in order, ``batch_size`` at a time (validation and prediction)."""
    return [list(range(i, min(i + batch_size, n))) for i in range(0, n, batch_size)]


class _ListBatchSampler(Sampler[list[int]]):
    def __init__(self, batches: list[list[int]]) -> None:
        self.batches = batches

    def __iter__(self) -> Iterator[list[int]]:
        return iter(self.batches)

    def __len__(self) -> int:
        return len(self.batches)


def make_loader(dataset: Dataset, batches: list[list[int]], num_workers: int, seed: int,
                pin_memory: bool = False) -> DataLoader:
    """A ``DataLoader`` that yields exactly ``batches`` (lists of rows), collated by the default collate;
    ``pin_memory`` (for a CUDA consumer) puts each batch in page-locked memory, so that its copy to the
    GPU (``.to(device, non_blocking=True)``) overlaps with the work already queued."""
    return DataLoader(
        dataset,
        batch_sampler=_ListBatchSampler(batches),
        num_workers=num_workers,
        generator=torch.Generator().manual_seed(seed),
        pin_memory=pin_memory,
    )
