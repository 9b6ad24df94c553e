"""Checkpoints: plain dicts of tensors and Python values, saved atomically, loaded with
``torch.load(weights_only=True)`` so a model file can never run code."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from torch import nn

from stereorisk.config import config_from_dict
from stereorisk.io import atomic_path
from stereorisk.nn.networks import network_from_config
from stereorisk.nn.weightfile import LEGACY_LOAD_HEADROOM, CheckpointError, load_weights_only  # noqa: F401 - re-exported

FORMAT = "stereorisk-checkpoint"
FORMAT_VERSION = 1


class ForeignCheckpoint(CheckpointError):
    """A loadable checkpoint dict without the stereorisk tag (e.g. an official ACVNet/GwcNet file)."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus the format tag) to ``path`` via a temporary file and an atomic rename."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, **payload}, tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint dict with ``weights_only=True``; one-line :class:`CheckpointError` otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    ckpt = load_weights_only(path, map_location)
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise (ForeignCheckpoint if isinstance(ckpt, dict) else CheckpointError)(f"{path}: not a stereorisk checkpoint (no '{FORMAT}' tag); pass a .pt written by 'stereorisk train'")
    version = ckpt.get("format_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise CheckpointError(f"{path}: format_version is {version!r}, not an integer; not a stereorisk checkpoint")
    types = {"model": dict, "config": dict, "recipe": dict, "step": int, "metrics": dict, "optimizer": dict,
             "scheduler": dict}
    for key, kind in types.items():
        if key in ckpt and ckpt[key] is not None and (not isinstance(ckpt[key], kind) or isinstance(ckpt[key], bool)):
            raise CheckpointError(f"{path}: its {key!r} is a {type(ckpt[key]).__name__}, expected a {kind.__name__}; "
                                  "not a checkpoint stereorisk wrote")
    if version > FORMAT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format {version} is newer than this stereorisk; upgrade it")
    return ckpt


def model_from_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Build the network stored in a checkpoint (a Stereo Risk network, or a published one whose
    config names an ``arch``) and load its weights; returns ``(model, checkpoint)``."""
    ckpt = load_checkpoint(path, map_location)
    try:
        model = network_from_config(ckpt["config"])
        model.load_state_dict(ckpt["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: checkpoint does not hold a valid model ({str(exc).splitlines()[0][:160]})") from exc
    return model, ckpt


# What a weights-only checkpoint keeps: enough to rebuild, evaluate and export the model.
WEIGHTS_KEYS = ("model", "config", "recipe", "step", "metrics", "risk_scale", "risk_calibration", "interval_scales",
                "interval_calibration", "risk_table", "averaged_from")


def save_weights(src: str | Path, dst: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write ``dst``: the checkpoint ``src`` without optimizer, scheduler and RNG state (about a
    third of the size; it can be evaluated, exported or used as ``--init``, not resumed), with
    ``extra`` entries of :data:`WEIGHTS_KEYS` (the risk calibration) added or replaced."""
    return save_checkpoint(dst, _weights_payload(load_checkpoint(src), extra))


def _weights_payload(ckpt: dict[str, Any], extra: dict[str, Any] | None) -> dict[str, Any]:
    """What :func:`save_weights` writes of a loaded checkpoint: its :data:`WEIGHTS_KEYS`, ``extra`` over them."""
    return {**{k: ckpt[k] for k in WEIGHTS_KEYS if k in ckpt}, **(extra or {})}


def average_weights(srcs: list[str | Path], dst: str | Path) -> Path:
    """Write ``dst``: a weights-only checkpoint whose floating-point tensors are the uniform mean of
    those of the checkpoints ``srcs`` (one run's states along a flat stretch of its curve: stochastic
    weight averaging, Izmailov et al. 2018, which lands nearer the middle of the flat basin than any
    one state). Batch-norm running statistics are averaged too (SWA proper recomputes them; the mean
    of nearby states' statistics is close) and integer buffers are the last state's. Config, recipe,
    step and metrics are the last state's; ``averaged_from`` records each source's file name and step.
    All sources must hold the same network (same config and tensor shapes)."""
    if len(srcs) < 2:
        raise CheckpointError("averaging needs at least two checkpoints")
    ckpts = [load_checkpoint(p) for p in srcs]
    last = ckpts[-1]

    def network(ck: dict):  # the config with defaults filled: a state saved before a field existed is the same net
        try:
            return config_from_dict(ck["config"])
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"a checkpoint without a valid config ({exc})") from exc

    want = network(last)
    for path, ck in zip(srcs, ckpts):
        if network(ck) != want or set(ck.get("model") or {}) != set(last["model"]):
            raise CheckpointError(f"{path}: holds another network than {srcs[-1]}; average states of one run only")
    mean: dict[str, torch.Tensor] = {}
    for key, value in last["model"].items():
        if any(ck["model"][key].shape != value.shape for ck in ckpts):
            raise CheckpointError(f"{key}: tensor shapes differ between the checkpoints; average states of one run only")
        if value.is_floating_point():  # accumulate in float64: the mean of float32 states, rounded once
            mean[key] = (sum(ck["model"][key].double() for ck in ckpts) / len(ckpts)).to(value.dtype)
        else:
            mean[key] = value
    if not all(bool(torch.isfinite(t).all()) for t in mean.values() if t.is_floating_point()):
        raise CheckpointError("the averaged weights are not finite; one of the checkpoints holds non-finite values")
    sources = [{"file": Path(p).name, "step": ck.get("step")} for p, ck in zip(srcs, ckpts)]
    return save_checkpoint(dst, _weights_payload(last, {"model": mean, "averaged_from": sources}))
