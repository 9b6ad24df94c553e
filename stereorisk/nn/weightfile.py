"""Reading a torch weights file safely: ``torch.load(weights_only=True)`` (no code in the file runs)
with its sizes bounded before anything is allocated. What :mod:`stereorisk.nn.checkpoint` loads
checkpoints with and :mod:`stereorisk.nn.efficientnet` its ImageNet state dict; it imports neither."""

from __future__ import annotations

import contextlib
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from stereorisk.errors import StereoRiskError
from stereorisk.limits import address_space_at_most


class CheckpointError(StereoRiskError):
    """A file that is not a readable stereorisk checkpoint."""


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
