"""``ModelConfig``: the architecture of ParallelNet and the baselines, beside the models it describes.

It holds the architecture only (what a checkpoint's weights need): how the branches run on a device is
the ``[gpu]`` table's ``branch_executor`` (``launch.settings.GpuConfig``). It is the ``[model]`` table of a
run config; ``launch.config.RunConfig`` composes it with the other owners' configs. ``validate`` raises
``ValueError`` naming the field and the fix."""

from __future__ import annotations

from dataclasses import dataclass, field

from data.index import HISTORY_BRANCH, HISTORY_STEPS
from data.raster import parse_layer_name
from fusion.hypothesis_fusion import FUSION_DECODERS, FUSION_READOUTS

MAX_SUBMISSION_MODES = 25  # the nuScenes prediction challenge accepts at most 25 modes per agent
ARCHS = ("parallelnet", "mtp", "covernet")
HEAD_INITS = ("default", "scaled")
PAPER_BRANCHES = ["drivable+lane", "lane+agents", "drivable", "agents"]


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
    head_init: str = "default"  # default | scaled (trajectory outputs start at 1/traj_scale of the default)
    fusion_dim: int = 128
    fusion_heads: int = 4
    fusion_layers: int = 2  # SAB (or ISAB) blocks before PMA
    fusion_inducing: int = 0  # >0: ISAB with this many inducing points instead of SAB
    fusion_use_feature: bool = True  # append each branch's pooled image feature to its hypotheses
    fusion_layer_norm: bool = False
    fusion_decoder: str = "pma"  # pma | mixture | refine | select: how the K modes are read out (fusion/)
    fusion_readout: str = "top"  # eval mode, K of the candidate modes: top | nms | coverage | minade
    fusion_radius: float = 2.0  # metres: the nms / coverage distance
    num_candidates: int = 0  # MTP: modes trained, of which the readout returns K (0 -> K); CoverNet: the
    # most likely set members a readout other than top picks its K from (0 -> 8 K); ParallelNet: 0
    covernet_eps: float = 4.0  # metres; greedy epsilon cover of the training futures
    covernet_max_candidates: int = 6000  # training futures considered for the cover (random subset)
    state_history: bool = False  # every head's state vector also holds the agent's past (2 s, 4 steps)

    @property
    def uses_history(self) -> bool:
        """Whether the inputs hold the agent's past (a ``history`` branch or ``state_history``)."""
        return self.state_history or HISTORY_BRANCH in self.branch_layers

    @property
    def state_dim(self) -> int:
        """Width of the state vector the model takes: 3, or 3 + 4 x 4 with the agent's past."""
        return 3 + 4 * HISTORY_STEPS if self.uses_history else 3

    @property
    def raster_layers(self) -> list[str]:
        """The branch layers that are images (every one but ``history``)."""
        return [n for n in self.branch_layers if n != HISTORY_BRANCH]

    def validate(self) -> None:
        """Check every field; ``ValueError`` naming the field and the fix."""
        self._check_arch()
        self._check_sizes()
        self._check_readout()
        self._check_candidates()

    def _check_arch(self) -> None:
        if self.arch not in ARCHS:
            raise ValueError(f"model.arch={self.arch!r} is not valid; choose one of {list(ARCHS)}")
        if not self.branch_layers:
            raise ValueError(
                f"model.branch_layers is empty; give at least one layer name, e.g. {PAPER_BRANCHES}"
            )
        _check_layer_names(self.raster_layers)
        if self.branch_layers.count(HISTORY_BRANCH) > 1 or (HISTORY_BRANCH in self.branch_layers
                                                            and not self.raster_layers):
            raise ValueError(f"model.branch_layers={self.branch_layers}: give 'history' at most once, "
                             "beside at least one raster layer")
        if self.arch != "parallelnet" and HISTORY_BRANCH in self.branch_layers:
            raise ValueError(f"model.arch={self.arch!r} has no history branch; give it the past beside its "
                             "state with model.state_history=true")
        if self.arch in ("mtp", "covernet") and len(self.branch_layers) != 1:
            raise ValueError(
                f"model.arch={self.arch!r} takes exactly one image (the stacked full raster); "
                f"got branch_layers={self.branch_layers}. Set e.g. "
                'model.branch_layers=["drivable+lane+ped_crossing+walkway+agents"]'
            )

    def _check_sizes(self) -> None:
        if not 1 <= self.num_modes <= MAX_SUBMISSION_MODES:
            raise ValueError(
                f"model.num_modes={self.num_modes}: the nuScenes prediction challenge accepts "
                f"1 to {MAX_SUBMISSION_MODES} modes; choose a value in that range"
            )
        if self.num_branch_modes < 1:
            raise ValueError("model.num_branch_modes must be >= 1")
        if not 0 < self.width_mult <= 4:
            raise ValueError(f"model.width_mult={self.width_mult} must be in (0, 4]")
        if self.hidden < 1 or self.fusion_dim < 1 or self.fusion_layers < 0 or self.fusion_inducing < 0:
            raise ValueError("model.hidden, fusion_dim must be >= 1 and fusion_layers, fusion_inducing >= 0")
        if self.fusion_heads < 1:
            raise ValueError(f"model.fusion_heads={self.fusion_heads} must be >= 1 (attention heads)")
        if self.fusion_dim % self.fusion_heads != 0:
            raise ValueError(
                f"model.fusion_dim={self.fusion_dim} must be a multiple of "
                f"model.fusion_heads={self.fusion_heads}"
            )
        if self.image_size < 32:
            raise ValueError(f"model.image_size={self.image_size} is too small for MobileNetV2 (>= 32 px)")
        if self.traj_scale <= 0:
            raise ValueError(f"model.traj_scale={self.traj_scale} must be > 0 (metres per output unit)")

    def _check_readout(self) -> None:
        if self.head_init not in HEAD_INITS:
            raise ValueError(
                f"model.head_init={self.head_init!r} is not valid; choose one of {list(HEAD_INITS)}"
            )
        if self.fusion_decoder not in FUSION_DECODERS:
            raise ValueError(f"model.fusion_decoder={self.fusion_decoder!r} is not valid; choose one of "
                             f"{list(FUSION_DECODERS)}")
        if self.fusion_readout not in FUSION_READOUTS:
            raise ValueError(f"model.fusion_readout={self.fusion_readout!r} is not valid; choose one of "
                             f"{list(FUSION_READOUTS)}")
        if self.fusion_radius <= 0:
            raise ValueError(f"model.fusion_radius={self.fusion_radius} must be > 0 (metres)")
        if self.fusion_readout != "top" and self.arch == "parallelnet" and self.fusion_decoder != "select":
            raise ValueError(f"model.fusion_readout={self.fusion_readout!r} reads out ParallelNet's select "
                             f"decoder (or MTP's and CoverNet's modes) only; set model.fusion_decoder="
                             f"\"select\" or model.fusion_readout=\"top\"")

    def _check_candidates(self) -> None:
        hypotheses = len(self.branch_layers) * self.num_branch_modes
        if (self.arch == "parallelnet" and self.fusion_decoder in ("refine", "select")
                and hypotheses < self.num_modes):
            raise ValueError(
                f"model.fusion_decoder={self.fusion_decoder!r} takes each of the {self.num_modes} modes from "
                "one of the "
                f"{len(self.branch_layers)} x {self.num_branch_modes} = {hypotheses} branch hypotheses; "
                f"raise model.num_branch_modes to at least {-(-self.num_modes // len(self.branch_layers))} "
                "or lower model.num_modes"
            )
        if self.num_candidates and self.arch == "parallelnet":
            raise ValueError(
                "model.num_candidates is for MTP and CoverNet; ParallelNet's candidates are its "
                "len(branch_layers) x num_branch_modes hypotheses: set model.num_branch_modes instead"
            )
        if self.num_candidates and not self.num_modes <= self.num_candidates <= 1000:
            raise ValueError(
                f"model.num_candidates={self.num_candidates}: the readout returns model.num_modes="
                f"{self.num_modes} of them; give 0 (as many as modes) or {self.num_modes} to 1000"
            )
        if self.covernet_eps <= 0:
            raise ValueError("model.covernet_eps must be > 0 (metres)")


def _check_layer_names(names: list[str]) -> None:
    for n in names:
        try:
            parse_layer_name(n)
        except ValueError as e:
            raise ValueError(f"model.branch_layers: {e}") from None
