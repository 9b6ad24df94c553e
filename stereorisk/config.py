"""Typed model configuration and the named presets (``paper``, ``small``, ``tiny``)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any
from stereorisk.errors import StereoRiskError

HEADS = ("risk", "expectation", "huber")  # huber: the paper's loss ablation (stereorisk.nn.risk.huber_risk)
KERNELS = ("laplacian", "gaussian")  # the risk layer's interpolation kernels (stereorisk.nn.risk)
# The matching features (stereorisk.nn.features): the paper's trainable ResNet, frozen ImageNet
# EfficientNet-Lite0 stages through a trainable adaptor, or both summed (issue 51's ablation).
FEATURES = ("resnet", "lite0", "lite0+resnet")
PAD_MULTIPLE = 32  # network inputs must be a multiple of this in H and W (three stride-2 stages and the hourglasses)


def plain_dict(obj: Any) -> dict[str, Any]:
    """A dataclass as a plain dict (tuples as lists): safe for ``torch.load(weights_only=True)``."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(obj).items()}


def from_plain_dict(cls: type, data: dict[str, Any], *, strict: bool = True) -> Any:
    """Inverse of :func:`plain_dict`; with ``strict`` unknown keys (a newer version's) are an error."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown and strict:
        raise StereoRiskError(f"unknown {cls.__name__} keys: {', '.join(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in names})


class _Stored:
    """Conversions every stored config shares (checkpoints and export metadata hold plain dicts)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (lists, numbers, strings) — safe for ``torch.load(weights_only=True)``."""
        return plain_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        """Inverse of :meth:`to_dict`; unknown keys are an error (a config from a newer version)."""
        return from_plain_dict(cls, data)

    def replace(self, **overrides: Any):
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **overrides)


@dataclass(frozen=True)
class ModelConfig(_Stored):
    """Everything that defines a Stereo Risk network. Disparities are in full-resolution pixels.

    Defaults are the ``paper`` preset (appendix tables of the paper).
    """

    # Largest disparity the coarse hypotheses cover: hypotheses are i * max_disp / coarse_hypotheses,
    # i = 0..N-1 (192 -> 0, 1, ..., 191 px, GwcNet/PSMNet's grid).
    max_disp: float = 192.0
    # Which features feed the cost volumes (FEATURES); a checkpoint saved before the field existed
    # is "resnet". adaptor_channels: the hidden width of the frozen backbone's adaptor.
    features: str = "resnet"
    adaptor_channels: int = 32
    # Feature extractor: stem width, ResNet stage widths and depths (stage 2 halves the resolution
    # to 1/4, stage 4 is dilated), SPP pool sizes at 1/4 resolution and branch width.
    stem_channels: int = 32
    stage_channels: tuple[int, int, int, int] = (32, 64, 128, 128)
    stage_blocks: tuple[int, int, int, int] = (3, 16, 3, 3)
    spp_pools: tuple[int, ...] = (64, 32, 16, 8)
    spp_channels: int = 32
    fusion_channels: int = 128
    coarse_features: int = 32  # 1/4-resolution feature map width
    fine_features: int = 16  # 1/2-resolution feature map width
    # Coarse stage: uniform hypotheses over [0, max_disp), 1/4-resolution matching.
    coarse_hypotheses: int = 192
    coarse_channels: int = 32  # C of the coarse hourglasses
    coarse_hourglasses: int = 3
    # Refined stage: per-pixel hypotheses spanning the coarse disparity's min..max in a window
    # (in 1/2-resolution pixels), 1/2-resolution matching.
    fine_hypotheses: int = 16
    fine_channels: int = 16
    fine_hourglasses: int = 3
    window: int = 12
    # Not in the paper: the refined range is widened to at least this many pixels around its centre,
    # so a window of constant coarse disparity does not collapse all hypotheses onto one value.
    min_range: float = 2.0
    # Not in the paper: before the window's min..max, the coarse map's near spots smaller than
    # range_opening x range_opening (1/2-res px) are removed (a grey opening, and a closing for the
    # far end), so one outlier cannot stretch its neighbours' ranges to it (the phantom near points
    # of issue 34, training/README.md). 1: off, the trained networks' behaviour; odd sizes only.
    range_opening: int = 1
    # Disparity head and its parameters (paper: Laplacian kernel, sigma 1.1 px, tolerance 0.1).
    head: str = "risk"
    kernel: str = "laplacian"
    sigma: float = 1.1
    tol: float = 0.1
    iters: int | None = None  # None: adaptive bisection; K: exactly K steps (exported models)
    solver: str = "bisect"  # bisect: Algorithm 1 (the paper's); exact: closed-form minimiser (no iterations)
    beta: float = 1.0  # Huber threshold of head "huber", px (the paper's loss ablation: 1, 4, 10)
    # Not in the paper: the risk output adds risk_edge px x the last stage's mass on its last (highest)
    # hypothesis. Mass piled there says the truth may lie beyond the refined window, where the L1 risk
    # of the distribution reads it as sharp, so safe (issue 51; training/README.md). 0: off, as trained.
    risk_edge: float = 0.0

    def __post_init__(self) -> None:
        self._check_types_and_ranges()
        check_head(self)
        if self.coarse_hypotheses % 4 or self.fine_hypotheses % 4:
            raise StereoRiskError("coarse_hypotheses and fine_hypotheses must be multiples of 4 (hourglass depth)")
        if self.max_disp <= 0:
            raise StereoRiskError(f"max_disp must be > 0, got {self.max_disp}")

    def _check_types_and_ranges(self) -> None:
        """Every field typed and bounded: a config read from an untrusted checkpoint must not hang
        (``iters`` 1e9), over-allocate (40,000 hypotheses) or compute nonsense (NaN ``max_disp``)."""
        def bad(name: str, what: str) -> StereoRiskError:
            return StereoRiskError(f"config field {name} is {getattr(self, name)!r}, expected {what}")

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        bounds = {"stem_channels": (1, 1024), "spp_channels": (1, 1024), "fusion_channels": (1, 4096),
                  "coarse_features": (1, 1024), "fine_features": (1, 1024), "coarse_hypotheses": (4, 1024),
                  "coarse_channels": (1, 1024), "coarse_hourglasses": (0, 16), "fine_hypotheses": (4, 256),
                  "fine_channels": (1, 1024), "fine_hourglasses": (0, 16), "window": (1, 256), "range_opening": (1, 15),
                  "adaptor_channels": (1, 1024)}
        for name, (lo, hi) in bounds.items():
            v = getattr(self, name)
            if not is_int(v) or not lo <= v <= hi:
                raise bad(name, f"an integer {lo}-{hi}")
        for name, (lo, hi) in {"stage_channels": (1, 1024), "stage_blocks": (0, 64), "spp_pools": (1, 1024)}.items():
            v = getattr(self, name)
            if not isinstance(v, tuple) or not 1 <= len(v) <= 8 or not all(is_int(x) and lo <= x <= hi for x in v):
                raise bad(name, f"a list of integers {lo}-{hi}")
        if self.features not in FEATURES:
            raise bad("features", " or ".join(FEATURES))
        if self.range_opening % 2 == 0:  # an even square has no centre: the opening would shift the map
            raise bad("range_opening", "an odd integer 1-15")
        if len(self.stage_channels) != 4 or len(self.stage_blocks) != 4:
            raise bad("stage_channels", "4 stage widths and 4 stage depths")
        v = self.max_disp
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not 0 < v <= 1024:
            raise bad("max_disp", "a number in (0, 1024]")
        if not isinstance(self.min_range, (int, float)) or not math.isfinite(self.min_range) or not 0 <= self.min_range <= 1024:
            raise bad("min_range", "a number in [0, 1024]")



def check_head(cfg: Any) -> None:
    """The head fields every network config shares: head, kernel, solver, iters, sigma, tol, beta, risk_edge."""
    def bad(name: str, what: str) -> StereoRiskError:
        return StereoRiskError(f"config field {name} is {getattr(cfg, name)!r}, expected {what}")

    if cfg.head not in HEADS:
        raise bad("head", " or ".join(HEADS))
    if cfg.kernel not in KERNELS:
        raise bad("kernel", " or ".join(KERNELS))
    if cfg.solver not in ("bisect", "exact"):
        raise bad("solver", "bisect or exact")
    for name, hi in (("sigma", 100.0), ("tol", 100.0), ("beta", 1024.0)):
        v = getattr(cfg, name)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not 0 < v <= hi:
            raise bad(name, f"a number in (0, {hi:g}]")
    if cfg.iters is not None and (not isinstance(cfg.iters, int) or isinstance(cfg.iters, bool) or not 1 <= cfg.iters <= 64):
        raise bad("iters", "None (adaptive) or an integer 1-64")
    v = cfg.risk_edge
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or not 0 <= v <= 1024:
        raise bad("risk_edge", "a number in [0, 1024] (px)")
    if cfg.head == "huber" and cfg.solver != "bisect":
        raise StereoRiskError("the Huber head has no closed-form solver: use solver bisect")


# Published cost-volume networks whose official checkpoints load as they are (stereorisk.nn.official).
ARCHS = ("acvnet", "gwcnet-g", "gwcnet-gc")
# Every ArchConfig network: the published ones and this project's CPU-cost design (issue 56's
# `fast`, stereorisk.nn.fast), which has no official checkpoint.
NETWORK_ARCHS = (*ARCHS, "fast")


@dataclass(frozen=True)
class ArchConfig(_Stored):
    """A published network (:data:`ARCHS`) with this project's swappable disparity head.

    The architecture is fixed by its official definition; only the head is configurable. ``head``
    defaults to ``expectation``, the official soft-argmin, so official weights give official
    results; ``risk`` minimises the continuous L1 risk instead (the paper's test-time swap).
    ``max_disp`` (full-resolution px): the official 192; the networks' 1/4-resolution volumes have
    ``max_disp / 4`` planes, which the hourglasses (GwcNet) and ACVNet's 4x4x4 attention windows
    at 1/16 resolution divide by 4 and 16. ``cost_filter`` (the ``fast`` network only, which has
    no official definition): blocks of its disparity-shared cost filter
    (:class:`~stereorisk.nn.fast.CostFilter`); 0, the first design, has none. ``cost_width``: that
    filter's correlation groups and channels (4, 8 or 16; 4 in every checkpoint saved before the
    field existed).
    """

    arch: str = "gwcnet-g"
    max_disp: float = 192.0
    head: str = "expectation"
    kernel: str = "laplacian"
    sigma: float = 1.1
    tol: float = 0.1
    iters: int | None = None
    solver: str = "bisect"
    beta: float = 1.0
    risk_edge: float = 0.0  # as ModelConfig's: the risk's term for mass on the last hypothesis (px)
    cost_filter: int = 0
    cost_width: int = 4

    def __post_init__(self) -> None:
        def bad(name: str, what: str) -> StereoRiskError:
            return StereoRiskError(f"config field {name} is {getattr(self, name)!r}, expected {what}")

        if self.arch not in NETWORK_ARCHS:
            raise bad("arch", " or ".join(NETWORK_ARCHS))
        if not isinstance(self.cost_filter, int) or isinstance(self.cost_filter, bool) or \
                not 0 <= self.cost_filter <= 8 or (self.cost_filter and self.arch != "fast"):
            raise bad("cost_filter", "0 to 8 blocks, and 0 for every network but fast")
        if self.cost_width not in (4, 8, 16) or isinstance(self.cost_width, bool) or \
                (self.cost_width != 4 and not self.cost_filter):
            raise bad("cost_width", "4, 8 or 16 (groups of the 32 feature channels), and 4 without a cost filter")
        multiple = 64 if self.arch == "acvnet" else 16
        if not isinstance(self.max_disp, (int, float)) or isinstance(self.max_disp, bool) or \
                not math.isfinite(self.max_disp) or self.max_disp != int(self.max_disp) or \
                not 0 < self.max_disp <= 768 or int(self.max_disp) % multiple:
            raise bad("max_disp", f"a multiple of {multiple} up to 768 px for {self.arch}")
        check_head(self)



def config_from_dict(data: dict[str, Any]) -> "ModelConfig | ArchConfig":
    """A stored config (checkpoint or export metadata): an :class:`ArchConfig` when it names an
    ``arch``, else a Stereo Risk :class:`ModelConfig`."""
    return ArchConfig.from_dict(data) if "arch" in data else ModelConfig.from_dict(data)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    # CPU-friendly: same structure, narrower and shallower, 48 coarse hypotheses (4 px apart, i.e.
    # one 1/4-resolution pixel) still covering 0-192 px so KITTI-size images work; one hourglass
    # per stage.
    "small": ModelConfig(
        stem_channels=16,
        stage_channels=(16, 32, 48, 48),
        stage_blocks=(1, 3, 1, 1),
        spp_channels=16,
        fusion_channels=48,
        coarse_features=16,
        fine_features=8,
        coarse_hypotheses=48,
        coarse_channels=12,
        coarse_hourglasses=1,
        fine_hypotheses=8,
        fine_channels=8,
        fine_hourglasses=1,
    ),
    # For tests only: the smallest network of the same structure.
    "tiny": ModelConfig(
        max_disp=64.0,
        stem_channels=8,
        stage_channels=(8, 8, 16, 16),
        stage_blocks=(1, 1, 1, 1),
        spp_channels=4,
        fusion_channels=16,
        coarse_features=8,
        fine_features=4,
        coarse_hypotheses=16,
        coarse_channels=4,
        coarse_hourglasses=1,
        fine_hypotheses=4,
        fine_channels=4,
        fine_hourglasses=1,
    ),
}


# Presets of the other networks a recipe can train: ``fast`` (issue 56, stereorisk.nn.fast), the
# 2-D network designed for CPU cost, with the L1-risk head and the cascade's 0-192 px range;
# ``fast-filter``, the same with a cost filter shared along the disparity axis before its 2-D
# aggregation (the second design, compared with the first in training/README.md).
ARCH_PRESETS: dict[str, ArchConfig] = {"fast": ArchConfig(arch="fast", head="risk"),
                                       "fast-filter": ArchConfig(arch="fast", head="risk", cost_filter=2)}


def get_config(preset: str = "paper", **overrides: Any) -> "ModelConfig | ArchConfig":
    """The named preset's config (:data:`PRESETS`, the cascade's; :data:`ARCH_PRESETS`, another
    network's) with ``overrides`` applied (validated)."""
    base = PRESETS.get(preset) or ARCH_PRESETS.get(preset)
    if base is None:
        raise StereoRiskError(f"unknown preset {preset!r}; choose one of {', '.join((*PRESETS, *ARCH_PRESETS))}")
    return base.replace(**overrides) if overrides else base
