"""Opening the nuScenes devkit on a dataroot (real nuScenes or an embedded world), with clear errors.

nusc, helper = open_nuscenes("worlds/mini", "v1.0-mini")
tokens = split_tokens("mini_train", "worlds/mini")   # ["<instance>_<sample>", ...]
nmap = open_map("worlds/mini", "boston-seaport")      # the devkit's NuScenesMap
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import threading
from pathlib import Path

from nuscenes import NuScenes
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.prediction import PredictHelper

MAP_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")
CHALLENGE_SPLITS = ("mini_train", "mini_val", "train", "train_val", "val")
# Map extents hard-coded in nuscenes-devkit 1.2.0 (metres, [width, height]) = the real canvas_edge;
# every agent and every predicted point must lie inside (outside counts as off-road).
MAP_EXTENTS: dict[str, tuple[float, float]] = {
    "singapore-onenorth": (1585.6, 2025.0),
    "singapore-hollandvillage": (2808.3, 2922.9),
    "singapore-queenstown": (3228.6, 3687.1),
    "boston-seaport": (2979.5, 2118.1),
}

# The 13 tables every nuScenes version folder holds (the devkit reads each at load).
NUSCENES_TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)

_cache: dict[tuple[str, str], tuple[NuScenes, PredictHelper]] = {}
_lock = threading.Lock()
_identities: dict[tuple[object, ...], str] = {}


class DatarootError(FileNotFoundError):
    """The dataroot is not a usable nuScenes folder; the message names what is missing and the fix."""


def _fix_hint(root: Path) -> str:
    return (
        f"build an embedded world with `parallelnet world --out {root} --preset mini` (or small), "
        "or pass --dataroot pointing at a real nuScenes folder that holds the version folder, "
        "maps/expansion/*.json and maps/prediction/prediction_scenes.json"
    )


def validate_dataroot(dataroot: str | Path, version: str) -> Path:
    """Check the files the devkit needs exist; return the resolved dataroot or raise ``DatarootError``."""
    root = Path(dataroot).expanduser().resolve()
    if not root.is_dir():
        raise DatarootError(f"dataroot {root} does not exist; {_fix_hint(root)}")
    vdir = root / version
    if not vdir.is_dir():
        present = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatarootError(
            f"version folder {vdir} is missing (found: {present or 'none'}); pass the right "
            f"--version or {_fix_hint(root)}"
        )
    missing = [t for t in NUSCENES_TABLES if not (vdir / f"{t}.json").exists()]
    if missing:
        raise DatarootError(f"{vdir} lacks the tables {', '.join(missing)}; {_fix_hint(root)}")
    maps = [loc for loc in MAP_LOCATIONS if not (root / "maps" / "expansion" / f"{loc}.json").exists()]
    if maps:
        raise DatarootError(
            f"map expansion files missing under {root / 'maps' / 'expansion'}: "
            f"{', '.join(maps)}; install the nuScenes map expansion (v1.3) or {_fix_hint(root)}"
        )
    return root


def open_nuscenes(dataroot: str | Path, version: str) -> tuple[NuScenes, PredictHelper]:
    """``NuScenes`` and ``PredictHelper`` for ``(dataroot, version)``, loaded once per process.

    :raises DatarootError: when the version folder, a table or a map-expansion file is missing.
    """
    root = validate_dataroot(dataroot, version)
    key = (str(root), version)
    with _lock:
        if key not in _cache:
            with contextlib.redirect_stdout(io.StringIO()):
                nusc = NuScenes(version=version, dataroot=str(root), verbose=False)
            _cache[key] = (nusc, PredictHelper(nusc))
        return _cache[key]


def open_map(dataroot: str | Path, map_name: str) -> NuScenesMap:
    """The devkit's ``NuScenesMap`` of ``map_name`` (one of ``MAP_LOCATIONS``) in ``dataroot``.

    :raises ValueError: for a map name that is not a nuScenes location.
    """
    if map_name not in MAP_LOCATIONS:
        raise ValueError(f"unknown map {map_name!r}; nuScenes maps are {', '.join(MAP_LOCATIONS)}")
    return NuScenesMap(dataroot=str(dataroot), map_name=map_name)


def dataroot_identity(dataroot: str | Path, version: str) -> str:
    """What a raster cache records to tell this dataroot from any other: a sha256 (hex) over the version
    folder's tables (``<version>/*.json``, name and bytes), ``maps/prediction/prediction_scenes.json``
    (name and bytes) and the names and sizes of the map-expansion files.

    Two copies of one dataroot give the same value wherever they live; another world (another seed, another
    nuScenes release) gives another. The tables are read once per process (the value is kept while no
    file changes its size or modification time).

    :raises DatarootError: the version folder or one of its tables is missing.
    """
    root = validate_dataroot(dataroot, version)
    tables = sorted((root / version).glob("*.json"))
    split_file = root / "maps" / "prediction" / "prediction_scenes.json"
    hashed = [*tables, *([split_file] if split_file.is_file() else [])]
    maps = sorted((root / "maps" / "expansion").glob("*.json"))
    stats = tuple((str(f), f.stat().st_size, f.stat().st_mtime_ns) for f in (*hashed, *maps))
    key = (str(root), version, stats)
    with _lock:
        if key in _identities:
            return _identities[key]
    h = hashlib.sha256()
    for f in hashed:
        h.update(f"{f.relative_to(root).as_posix()}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            while block := fh.read(1 << 22):
                h.update(block)
    for f in maps:
        h.update(f"{f.relative_to(root).as_posix()}\0{f.stat().st_size}\0".encode())
    digest = h.hexdigest()
    with _lock:
        _identities[key] = digest
    return digest


def default_splits(version: str) -> tuple[str, str]:
    """(train split, reported split) of the prediction challenge for a version: what a model trains on and
    what its results are reported on."""
    return ("mini_train", "mini_val") if version == "v1.0-mini" else ("train", "val")


def selection_split(version: str) -> str | None:
    """The split that chooses checkpoints and settings without touching the reported one: ``train_val``
    (held-out training scenes of the challenge) for ``v1.0-trainval``; ``None`` for ``v1.0-mini``, which
    has only ``mini_train`` and ``mini_val``."""
    return None if version == "v1.0-mini" else "train_val"


def split_tokens(split: str, dataroot: str | Path) -> list[str]:
    """The challenge's ``"<instance>_<sample>"`` tokens of ``split`` (via ``get_prediction_challenge_split``).

    :raises ValueError: for an unknown split or one with no agents in this dataroot.
    """
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    if split not in CHALLENGE_SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(CHALLENGE_SPLITS)}")
    root = Path(dataroot).expanduser().resolve()
    path = root / "maps" / "prediction" / "prediction_scenes.json"
    if not path.exists():
        raise DatarootError(f"{path} is missing; {_fix_hint(root)}")
    tokens = get_prediction_challenge_split(split, dataroot=str(root))
    if not tokens:
        raise ValueError(
            f"split {split!r} has no challenge agents in {root} (a mini world has mini_train/"
            "mini_val, a trainval world train/train_val/val); pick a split this dataroot has"
        )
    return tokens
