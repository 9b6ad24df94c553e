"""Checkpoints: plain dicts of tensors and Python values, saved atomically, loaded with
``torch.load(weights_only=True)`` so a model file can never run code."""

from __future__ import annotations

import contextlib
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from torch import nn

from stereorisk.config import config_from_dict
from stereorisk.io import atomic_path
from stereorisk.nn.networks import network_from_config
from stereorisk.limits import address_space_at_most

FORMAT = "stereorisk-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A file that is not a readable stereorisk checkpoint."""


class ForeignCheckpoint(CheckpointError):
    """A loadable checkpoint dict without the stereorisk tag (e.g. an official ACVNet/GwcNet file)."""


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (plus the format tag) to ``path`` via a temporary file and an atomic rename."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, **payload}, tmp)
    return path


# What loading a legacy (pre-zip) file may allocate beyond its own size: its storages declare their
# sizes in headers that the loader trusts (each storage is allocated, then read).
LEGACY_LOAD_HEADROOM = 512 << 20


def _check_tensors(obj: Any, path: Path, depth: int = 0) -> None:
    """A :class:`CheckpointError` for any tensor without data here: meta tensors (shapes only;
    copying from one fails deep inside ``load_state_dict``), sparse or other non-strided layouts."""
    if depth > 16:
        raise CheckpointError(f"{path}: nested deeper than 16 levels; not a checkpoint")
    if isinstance(obj, torch.Tensor):
        if obj.is_meta or obj.layout != torch.strided:
            raise CheckpointError(f"{path}: holds a tensor without data ({'meta' if obj.is_meta else obj.layout}); "
                                  "save the checkpoint from a model whose weights are loaded")
    elif isinstance(obj, dict):
        for v in obj.values():
            _check_tensors(v, path, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _check_tensors(v, path, depth + 1)


def load_weights_only(path: Path, map_location: str | torch.device = "cpu", what: str = "stereorisk checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` (no code in the file runs); a file the safe unpickler
    cannot read is a one-line :class:`CheckpointError` ("not a loadable WHAT").

    Sizes are bounded before anything is allocated: a zip checkpoint must be as torch writes it
    (:func:`~stereorisk.modelfile.stored_members`: nothing compressed, names unambiguous; torch
    then checks each storage's declared size against its record), and a legacy file loads with
    the address space capped at its size plus :data:`LEGACY_LOAD_HEADROOM`."""
    from stereorisk.modelfile import ModelFileError, stored_members

    size = Path(path).stat().st_size
    legacy = not zipfile.is_zipfile(path)
    try:
        if not legacy:
            with zipfile.ZipFile(path) as zf:
                stored_members(zf, what)
        with address_space_at_most(4 * size + LEGACY_LOAD_HEADROOM) if legacy else contextlib.nullcontext():
            data = torch.load(path, map_location=map_location, weights_only=True)
    except ModelFileError as exc:
        raise CheckpointError(f"{path}: not a loadable {what} ({exc})") from None
    except MemoryError:
        raise CheckpointError(f"{path}: not a loadable {what} (it declares more data than its {size / 2**20:.1f} MiB "
                              "hold)") from None
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError, AttributeError,
            NotImplementedError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if legacy and ("alloc" in first.lower() or "memory" in first.lower()):
            first = f"it declares more data than its {size / 2**20:.1f} MiB hold"
        raise CheckpointError(f"{path}: not a loadable {what} ({first[:160]})") from exc
    _check_tensors(data, path)
    return data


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
