"""Typed run configuration: a tree of dataclasses, loaded from TOML presets or files, with overrides.

    cfg = load_config("quick", ["model.num_modes=6", "train.epochs=3"])

``preset_or_path`` is a preset name (``quick``, ``paper``: ``launch/presets/<name>.toml``) or a path to a
TOML file. A file may name a preset to start from with a top-level ``preset = "quick"`` key. Overrides
are ``section.key=value`` with TOML values (``model.branch_layers=["drivable","agents"]``; bare words are
strings). Every key is checked: an unknown one is an error that names the valid keys.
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

from fusion.losses import LossConfig

PRESET_DIR = Path(__file__).resolve().parent / "presets"
MAX_SUBMISSION_MODES = 25  # the nuScenes prediction challenge accepts at most 25 modes per agent
ARCHS = ("parallelnet", "mtp", "covernet")
BRANCH_EXECUTORS = ("auto", "sequential", "streams", "batched")  # parallel_backbones.executors.EXECUTORS
PAPER_BRANCHES = ["drivable+lane", "lane+agents", "drivable", "agents"]


class ConfigError(ValueError):
    """A run configuration that cannot be used (unknown key, wrong type, invalid value)."""


@dataclass
class DataConfig:
    """Where the samples come from."""

    dataroot: str = "worlds/small"
    version: str = "v1.0-trainval"
    train_split: str = ""  # "" -> data.nuscenes_io.default_splits(version)[0]
    val_split: str = ""  # "" -> default_splits(version)[1]
    cache: str = ""  # raster cache folder ("" -> rasterize on the fly)
    num_workers: int = 0
    max_train_samples: int = 0  # 0 = all
    max_val_samples: int = 0  # 0 = all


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

    def to_raster_config(self) -> Any:
        """The ``data.raster.RasterConfig`` of these settings (same field of view, ``image_size`` rows)."""
        from data.raster import RasterConfig

        rc = RasterConfig(
            resolution=self.resolution,
            meters_ahead=self.meters_ahead,
            meters_behind=self.meters_behind,
            meters_left=self.meters_left,
            meters_right=self.meters_right,
            seconds_of_history=self.seconds_of_history,
        )
        if rc.image_size[0] != self.image_size:
            raise ConfigError(
                f"raster.image_size={self.image_size} gives {rc.image_size[0]} rows at "
                f"resolution {self.resolution}; choose a size that divides the field of view"
            )
        return rc


@dataclass
class ModelConfig:
    """Model architecture. ``arch``: parallelnet | mtp (devkit MTP on one image) | covernet (devkit)."""

    arch: str = "parallelnet"
    branch_layers: list[str] = field(default_factory=lambda: list(PAPER_BRANCHES))
    num_modes: int = 12  # K, output modes
    num_branch_modes: int = 12  # K_b, hypotheses per branch
    image_size: int = 0  # 0 -> raster.image_size
    width_mult: float = 1.0  # MobileNetV2 width multiplier
    hidden: int = 4096  # width of the first fully connected layer of each head
    traj_scale: float = 10.0  # metres per unit of the heads' trajectory outputs (1 = the devkit head)
    fusion_dim: int = 128
    fusion_heads: int = 4
    fusion_layers: int = 2  # SAB (or ISAB) blocks before PMA
    fusion_inducing: int = 0  # >0: ISAB with this many inducing points instead of SAB
    fusion_use_feature: bool = True  # append each branch's pooled image feature to its hypotheses
    fusion_layer_norm: bool = False
    covernet_eps: float = 4.0  # metres; greedy epsilon cover of the training futures
    covernet_max_candidates: int = 6000  # training futures considered for the cover (random subset)
    # how the branches run on one device (not architecture: checkpoints ignore it; docs/gpu.md)
    branch_executor: str = "auto"  # auto | sequential | streams | batched

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise ConfigError(f"model.arch={self.arch!r} is not valid; choose one of {list(ARCHS)}")
        if not self.branch_layers:
            raise ConfigError(
                f"model.branch_layers is empty; give at least one layer name, e.g. {PAPER_BRANCHES}"
            )
        _check_layer_names(self.branch_layers)
        if self.arch in ("mtp", "covernet") and len(self.branch_layers) != 1:
            raise ConfigError(
                f"model.arch={self.arch!r} takes exactly one image (the stacked full raster); "
                f"got branch_layers={self.branch_layers}. Set e.g. "
                'model.branch_layers=["drivable+lane+ped_crossing+walkway+agents"]'
            )
        if not 1 <= self.num_modes <= MAX_SUBMISSION_MODES:
            raise ConfigError(
                f"model.num_modes={self.num_modes}: the nuScenes prediction challenge accepts "
                f"1 to {MAX_SUBMISSION_MODES} modes; choose a value in that range"
            )
        if self.num_branch_modes < 1:
            raise ConfigError("model.num_branch_modes must be >= 1")
        if not 0 < self.width_mult <= 4:
            raise ConfigError(f"model.width_mult={self.width_mult} must be in (0, 4]")
        if self.hidden < 1 or self.fusion_dim < 1 or self.fusion_layers < 0 or self.fusion_inducing < 0:
            raise ConfigError("model.hidden, fusion_dim must be >= 1 and fusion_layers, fusion_inducing >= 0")
        if self.fusion_dim % self.fusion_heads != 0:
            raise ConfigError(
                f"model.fusion_dim={self.fusion_dim} must be a multiple of "
                f"model.fusion_heads={self.fusion_heads}"
            )
        if self.image_size < 32:
            raise ConfigError(f"model.image_size={self.image_size} is too small for MobileNetV2 (>= 32 px)")
        if self.traj_scale <= 0:
            raise ConfigError(f"model.traj_scale={self.traj_scale} must be > 0 (metres per output unit)")
        if self.covernet_eps <= 0:
            raise ConfigError("model.covernet_eps must be > 0 (metres)")
        if self.branch_executor not in BRANCH_EXECUTORS:
            raise ConfigError(
                f"model.branch_executor={self.branch_executor!r} is not valid; choose one of "
                f"{list(BRANCH_EXECUTORS)}"
            )


@dataclass
class OptimConfig:
    name: str = "adam"  # adam | adamw | sgd
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    momentum: float = 0.9  # sgd only
    grad_clip: float = 0.0  # max gradient norm; 0 = off


@dataclass
class TrainConfig:
    epochs: int = 20
    batch_size: int = 100
    eval_batch_size: int = 0  # 0 -> batch_size
    max_steps: int = 0  # 0 = no limit (stop after `epochs`)
    seed: int = 0
    log_every: int = 10
    best_metric: str = "val_loss"  # val_loss or a validation metric (minADE_5, MissRate_5, ...); lower wins
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    threads: int = 0  # torch intra-op threads; 0 = torch default
    progress: bool = True


@dataclass
class DistConfig:
    """Settings of the distributed runner (``parallel_backbones.runner``); unused by single-process runs."""

    backend: str = "auto"  # auto (nccl with GPUs, else gloo) | gloo | nccl
    placement: str = "auto"  # auto, or a comma list such as "dp=2,micro_batches=2"
    dp: int = 0  # data-parallel replicas of the branch layout; 0 = automatic
    dedicated_fusion: bool = False  # the fusion gets a rank of its own
    micro_batches: int = 1
    cores: int = 0  # CPU threads per rank; 0 = automatic
    timeout_s: float = 300.0


@dataclass
class GpuConfig:
    """CUDA settings of single-process training and the benchmarks (docs/gpu.md); CPU runs ignore
    ``channels_last`` = auto and ``compile`` stays off unless asked for."""

    channels_last: str = "auto"  # auto (on for CUDA, off on CPU) | on | off
    autocast: str = "off"  # off | bf16 (torch.autocast with bfloat16 around forward + loss)
    compile: bool = False  # torch.compile the model's forward
    compile_mode: str = "default"  # default | reduce-overhead | max-autotune

    def validate(self) -> None:
        if self.channels_last not in ("auto", "on", "off"):
            raise ConfigError(f"gpu.channels_last={self.channels_last!r}; choose auto, on or off")
        if self.autocast not in ("off", "bf16"):
            raise ConfigError(
                f"gpu.autocast={self.autocast!r}; choose off or bf16 (fp16 would need a gradient scaler)"
            )
        if self.compile_mode not in ("default", "reduce-overhead", "max-autotune"):
            raise ConfigError(
                f"gpu.compile_mode={self.compile_mode!r}; choose default, reduce-overhead or max-autotune"
            )


@dataclass
class RunConfig:
    data: DataConfig = field(default_factory=DataConfig)
    raster: RasterSettings = field(default_factory=RasterSettings)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    dist: DistConfig = field(default_factory=DistConfig)
    gpu: GpuConfig = field(default_factory=GpuConfig)

    def validate(self) -> RunConfig:
        if self.model.image_size == 0:
            self.model.image_size = self.raster.image_size
        elif self.model.image_size != self.raster.image_size:
            raise ConfigError(
                f"model.image_size={self.model.image_size} differs from raster.image_size="
                f"{self.raster.image_size}; set only raster.image_size"
            )
        self.model.validate()
        self.gpu.validate()
        try:
            self.loss.validate()
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.optim.name not in ("adam", "adamw", "sgd"):
            raise ConfigError(f"optim.name={self.optim.name!r}; choose adam, adamw or sgd")
        if self.train.batch_size < 1 or self.train.epochs < 0 or self.train.max_steps < 0:
            raise ConfigError("train.batch_size must be >= 1, train.epochs and train.max_steps >= 0")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_layer_names(names: list[str]) -> None:
    try:
        from data.raster import parse_layer_name
    except ImportError:  # the rasterizer is not installed: check against the base layers of the paper
        base = ("drivable", "lane", "ped_crossing", "walkway", "agents")

        def parse_layer_name(name: str) -> tuple[str, ...]:
            parts = tuple(name.split("+"))
            bad = [p for p in parts if p not in base]
            if bad or not name:
                raise ValueError(
                    f"unknown layer {name!r}; a layer is one or more of {list(base)} joined by '+'"
                )
            return parts

    for n in names:
        try:
            parse_layer_name(n)
        except ValueError as e:
            raise ConfigError(f"model.branch_layers: {e}") from None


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


def config_from_dict(table: dict[str, Any]) -> RunConfig:
    cfg = RunConfig()
    _apply(cfg, table)
    return cfg.validate()


# ----------------------------------------------------------------------------------------------- writing
def _toml_value(v: Any) -> str:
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
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(cfg: RunConfig) -> str:
    lines = []
    for section, values in cfg.to_dict().items():
        lines.append(f"[{section}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in values.items())
        lines.append("")
    return "\n".join(lines)


def save_config(cfg: RunConfig, path: Path) -> None:
    """Write the resolved config atomically (temporary name, then rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(to_toml(cfg))
    tmp.replace(path)
