"""Typed run configuration: a tree of dataclasses, loaded from TOML presets or files, with overrides.

    cfg = load_config("quick", ["model.num_modes=6", "train.epochs=3"])

``preset_or_path`` is a preset name (``quick``, ``paper``, ``study``, ``tiny``:
``launch/presets/<name>.toml``) or a path to a TOML file. A file may name a preset to start from with a
top-level ``preset = "quick"`` key. Overrides are ``section.key=value`` with TOML values
(``model.branch_layers=["drivable","agents"]``; bare words are strings). Every key is checked: an unknown
one is an error that names the valid keys; the loaded config is validated once, here.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data.atomic import atomic_write_text
from data.dataset import DataConfig
from data.raster.config import RasterSettings
from fusion.losses import LossConfig
from launch.settings import GpuConfig, OptimConfig, TrainConfig
from parallel_backbones.config import ModelConfig
from parallel_backbones.placement import DistConfig

PRESET_DIR = Path(__file__).resolve().parent / "presets"


class ConfigError(ValueError):
    """A run configuration that cannot be used (unknown key, wrong type, invalid value)."""


@dataclass
class RunConfig:
    """A whole run: each section is its owner's config (``[data]`` ``data.dataset.DataConfig``, ``[raster]``
    ``data.raster.RasterSettings``, ``[model]`` ``parallel_backbones.config.ModelConfig``, ``[loss]``
    ``fusion.losses.LossConfig``, ``[optim]``/``[train]``/``[gpu]`` ``launch.settings``, ``[dist]``
    ``parallel_backbones.placement.DistConfig``)."""

    data: DataConfig = field(default_factory=DataConfig)
    raster: RasterSettings = field(default_factory=RasterSettings)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    dist: DistConfig = field(default_factory=DistConfig)
    gpu: GpuConfig = field(default_factory=GpuConfig)

    def validate(self) -> RunConfig:
        """Check every section (its owner's ``validate``) and the rules across sections; ``ConfigError``
        names the key and the fix. Fills ``model.image_size`` from ``raster.image_size``."""
        if self.model.image_size == 0:
            self.model.image_size = self.raster.image_size
        elif self.model.image_size != self.raster.image_size:
            raise ConfigError(
                f"model.image_size={self.model.image_size} differs from raster.image_size="
                f"{self.raster.image_size}; set only raster.image_size"
            )
        for section in (self.data, self.model, self.gpu, self.loss, self.optim, self.train, self.dist):
            try:
                section.validate()
            except ValueError as e:
                raise ConfigError(str(e)) from None
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------------- loading
def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (list,):
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return [_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        raise ConfigError(f"{where}: union types are not supported in configs")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is str:
        if isinstance(value, int) and not isinstance(value, bool):
            return str(value)  # a bare number where a string is read (train.trace_steps=3): its text
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")


def _apply(obj: Any, table: dict[str, Any], prefix: str = "") -> None:
    types_ = _field_types(type(obj))
    for key, value in table.items():
        where = f"{prefix}{key}"
        if key not in types_:
            raise ConfigError(
                f"unknown config key {where!r}; valid keys in "
                f"{prefix.rstrip('.') or 'the top level'}: {sorted(types_)}"
            )
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"{where} is a section; give a table, e.g. [{where}]")
            _apply(current, value, f"{where}.")
        else:
            setattr(obj, key, _coerce(value, types_[key], where))


def _parse_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text  # a bare word: a string


def parse_override(item: str) -> dict[str, Any]:
    """``"model.num_modes=6"`` -> ``{"model": {"num_modes": 6}}``."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} must look like section.key=value (e.g. train.epochs=3)")
    key, text = item.split("=", 1)
    parts = key.strip().split(".")
    if any(not p for p in parts):
        raise ConfigError(f"override {item!r} has an empty key part")
    out: dict[str, Any] = {}
    node = out
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = _parse_value(text.strip())
    return out


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.toml"))


def _read_toml(preset_or_path: str) -> dict[str, Any]:
    path = Path(preset_or_path)
    if not (path.suffix == ".toml" or path.exists()):
        path = PRESET_DIR / f"{preset_or_path}.toml"
        if not path.exists():
            raise ConfigError(
                f"unknown preset {preset_or_path!r}; presets: {preset_names()}, "
                "or give the path to a .toml file"
            )
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    with open(path, "rb") as f:
        try:
            table = tomllib.load(f)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: invalid TOML: {e}") from None
    base = table.pop("preset", None)
    if base is not None:
        parent = _read_toml(str(base))
        _merge(parent, table)
        table = parent
    return table


def _merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
    for k, v in src.items():
        if isinstance(v, dict) and isinstance(dst.get(k), dict):
            _merge(dst[k], v)
        else:
            dst[k] = v


def load_config(preset_or_path: str, overrides: list[str] | None = None) -> RunConfig:
    """Build a validated ``RunConfig`` from a preset name or TOML path plus ``key=value`` overrides."""
    table = _read_toml(preset_or_path)
    for item in overrides or []:
        _merge(table, parse_override(item))
    return config_from_dict(table)


# keys that moved to another section: (old section, key) -> new section. Config files written before the
# move (every run folder's config.toml) load with the value in its new place.
MOVED_KEYS: dict[tuple[str, str], str] = {("model", "branch_executor"): "gpu"}


def _move_keys(table: dict[str, Any]) -> None:
    for (old, key), new in MOVED_KEYS.items():
        section = table.get(old)
        if not (isinstance(section, dict) and key in section):
            continue
        value = section.pop(key)
        target = table.setdefault(new, {})
        if key in target and target[key] != value:
            raise ConfigError(
                f"{old}.{key} is now {new}.{key} and both are given ({value!r}, {target[key]!r}); "
                f"set only {new}.{key}"
            )
        target[key] = value


def config_from_dict(table: dict[str, Any]) -> RunConfig:
    """A validated ``RunConfig`` from nested tables (as TOML gives them); moved keys are accepted."""
    _move_keys(table)
    cfg = RunConfig()
    _apply(cfg, table)
    return cfg.validate()


# ----------------------------------------------------------------------------------------------- writing
def toml_value(v: Any) -> str:
    """``v`` (bool, int, float, string or a list of them) as a TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v) or math.isnan(v):
            return {True: "inf", False: "-inf"}[v > 0] if math.isinf(v) else "nan"
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: RunConfig) -> str:
    lines = []
    for section, values in cfg.to_dict().items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {toml_value(v)}" for k, v in values.items())
        lines.append("")
    return "\n".join(lines)


def save_config(cfg: RunConfig, path: Path) -> None:
    """Write the resolved config atomically (temporary name, then rename)."""
    atomic_write_text(path, to_toml(cfg))
