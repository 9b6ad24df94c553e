"""Every network a stored config can name: the Stereo Risk cascade (a :class:`~stereorisk.config.ModelConfig`)
and the published cost-volume networks (an :class:`~stereorisk.config.ArchConfig`: ACVNet, GwcNet-g,
GwcNet-gc), built with random weights. What :mod:`stereorisk.nn.checkpoint` rebuilds a checkpoint's
model with and :mod:`stereorisk.nn.official` loads official weights into; it imports neither.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from stereorisk.nn.acvnet import ACVNet
from stereorisk.config import ArchConfig, ModelConfig, config_from_dict, get_config
from stereorisk.nn.fast import FastStereo
from stereorisk.nn.gwcnet import CostVolumeNet, GwcNet
from stereorisk.nn.model import StereoRisk

NETWORKS: dict[str, type[CostVolumeNet] | type[FastStereo]] = {"acvnet": ACVNet, "gwcnet-g": GwcNet, "gwcnet-gc": GwcNet,
                                                               "fast": FastStereo}


def build_arch(arch: str, **head: Any) -> CostVolumeNet:
    """A published network with random weights: ``arch`` one of :data:`~stereorisk.config.ARCHS`,
    ``head`` fields of :class:`~stereorisk.config.ArchConfig` (``head="risk"``, ``sigma`` ...)."""
    cfg = ArchConfig(arch=arch, **head)
    return NETWORKS[cfg.arch](cfg)


def network_from_config(cfg: ModelConfig | ArchConfig | dict[str, Any]) -> nn.Module:
    """The network a stored config describes: a :class:`~stereorisk.nn.model.StereoRisk` or a published one."""
    cfg = config_from_dict(cfg) if isinstance(cfg, dict) else cfg
    return NETWORKS[cfg.arch](cfg) if isinstance(cfg, ArchConfig) else StereoRisk(cfg)


def build_model(preset: str = "paper", **overrides: Any) -> nn.Module:
    """Build a network from a named preset (``paper``, ``small``, ``tiny``: the cascade,
    :class:`~stereorisk.nn.model.StereoRisk`; ``fast``: :class:`~stereorisk.nn.fast.FastStereo`).

    ``overrides`` replace config fields, e.g. ``build_model("small", head="expectation")``.
    Returns an ``nn.Module`` in training mode with random weights.
    """
    return network_from_config(get_config(preset, **overrides))
