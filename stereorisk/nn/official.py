"""Official checkpoints of published networks (ACVNet, GwcNet-g, GwcNet-gc): read them safely,
tell which network they hold and load them strictly (:mod:`stereorisk.nn.networks` builds them).

An official checkpoint is what the authors' ``main.py`` saves: ``torch.save({"epoch": ...,
"model": model.state_dict(), "optimizer": ...})`` with every key prefixed ``module.`` by
``nn.DataParallel``. It loads with ``torch.load(weights_only=True)`` (tensors, numbers and dicts
only), so no code in the file runs. ``--model acvnet:PATH`` names the network; a bare path is
recognised from its keys (each network has keys the others lack).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from stereorisk.nn.checkpoint import CheckpointError, ForeignCheckpoint, load_weights_only, model_from_checkpoint
from stereorisk.config import ARCHS
from stereorisk.nn.gwcnet import CostVolumeNet
from stereorisk.io import checked_file
from stereorisk.nn.networks import NETWORKS, build_arch, network_from_config  # noqa: F401 - also this module's API

# Parameter counts of the official definitions (gangweiX/ACVNet models/acv.py at maxdisp 192,
# xy-guo/GwcNet models/gwcnet.py); the networks here must have exactly these.
OFFICIAL_PARAMETERS = {"acvnet": 7_173_488, "gwcnet-g": 6_518_560, "gwcnet-gc": 6_909_728}
# A key only that network's checkpoints hold, tested in this order.
_SIGNATURES = (("acvnet", "patch_l1.weight"), ("gwcnet-gc", "feature_extraction.lastconv.2.weight"),
               ("gwcnet-g", "dres4.conv1.0.0.weight"))
class UnknownCheckpoint(CheckpointError):
    """A checkpoint dict that holds no weights of a known network; ``reason`` says what it lacks."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.reason = reason


MAX_CHECKPOINT_BYTES = 2 << 30  # official checkpoints are 30-90 MB (with optimizer state)


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(state_dict, info)`` of an official checkpoint: the weights under ``model`` (or
    ``state_dict``, or the file itself when it is one), ``module.`` prefixes removed; ``info`` holds
    the ``epoch`` when the file has one. A :class:`CheckpointError` for anything else."""
    path = checked_file(path, MAX_CHECKPOINT_BYTES, CheckpointError, "checkpoint file", "any ACVNet/GwcNet checkpoint")
    data = load_weights_only(path, what="checkpoint")
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: holds a {type(data).__name__}, not a checkpoint dict")
    weights = next((data[k] for k in ("model", "state_dict") if isinstance(data.get(k), dict)), data)
    bad = next((k for k, v in weights.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)), None)
    if bad is not None or not weights:
        raise UnknownCheckpoint(path, "no weights found (expected a state_dict under 'model', as the official code saves)")
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in weights.items()}
    epoch = data.get("epoch")
    return state, {"epoch": epoch if isinstance(epoch, int) and not isinstance(epoch, bool) else None}


def detect_arch(state: dict[str, torch.Tensor], path: str | Path = "checkpoint") -> str:
    """The network whose keys ``state`` holds; a :class:`CheckpointError` when none matches."""
    for arch, key in _SIGNATURES:
        if key in state:
            return arch
    raise UnknownCheckpoint(path, f"its keys match none of {', '.join(ARCHS)} (first key {next(iter(state))!r}); "
                                  "pass `model` ARCH:PATH for one of these, or a stereorisk checkpoint")


def check_keys(model: nn.Module, state: dict[str, torch.Tensor], arch: str, path: str | Path) -> None:
    """A one-line :class:`CheckpointError` naming the first missing, unexpected or mis-shaped key."""
    expected = model.state_dict()
    # BatchNorm's batch counters are unused at inference and absent from pre-0.4.1 checkpoints
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    extra = [k for k in state if k not in expected]
    shaped = [k for k in expected if k in state and state[k].shape != expected[k].shape]
    where = f"{path}: not an official {arch} checkpoint"
    if missing:
        raise CheckpointError(f"{where}: missing key {missing[0]!r} (and {len(missing) - 1} more)" if len(missing) > 1
                              else f"{where}: missing key {missing[0]!r}")
    if extra:
        raise CheckpointError(f"{where}: unexpected key {extra[0]!r}" + (f" (and {len(extra) - 1} more)" if len(extra) > 1 else ""))
    if shaped:
        k = shaped[0]
        raise CheckpointError(f"{where}: key {k!r} has shape {list(state[k].shape)}, the network's is {list(expected[k].shape)}")
    bad = next((k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()), None)
    if bad is not None:
        raise CheckpointError(f"{path}: key {bad!r} holds NaN or infinite values; the checkpoint is broken")


def load_official(path: str | Path, arch: str | None = None, **head: Any) -> tuple[CostVolumeNet, dict[str, Any]]:
    """Load an official ACVNet/GwcNet checkpoint (``arch`` None: detected from the keys) into its
    network with ``head`` settings; returns ``(model, info)`` with ``arch``, ``epoch``, ``recipe`` and
    ``step`` (the fields reports read from a stereorisk checkpoint)."""
    state, info = read_state_dict(path)
    arch = arch or detect_arch(state, path)
    if arch not in NETWORKS:
        raise CheckpointError(f"unknown network {arch!r}; choose one of {', '.join(ARCHS)}")
    model = build_arch(arch, **head)
    check_keys(model, state, arch, path)
    model.load_state_dict(state, strict=False)  # strict apart from num_batches_tracked (check_keys)
    return model.eval(), {"arch": arch, "epoch": info["epoch"], "recipe": {"name": f"official {arch}", "preset": ""},
                          "step": info["epoch"], "config": model.cfg.to_dict()}


def load_network(path: str | Path, arch: str | None = None) -> tuple[nn.Module, dict[str, Any]]:
    """Any checkpoint a user can hand the tool: a stereorisk ``.pt`` (``(model, checkpoint dict)``,
    :func:`~stereorisk.nn.checkpoint.model_from_checkpoint`), or an official ACVNet/GwcNet file
    (``arch`` names it, else it is detected; ``(model, info)`` of :func:`load_official`)."""
    if arch is not None:
        return load_official(path, arch)
    try:
        return model_from_checkpoint(path)
    except ForeignCheckpoint:
        pass
    try:
        return load_official(path)
    except UnknownCheckpoint as exc:
        raise CheckpointError(f"{path}: not a stereorisk checkpoint (no 'stereorisk-checkpoint' tag) nor an official "
                              f"ACVNet/GwcNet one ({exc.reason.split(';')[0]}); pass a .pt written by 'stereorisk train' "
                              "or ARCH:PATH") from None
