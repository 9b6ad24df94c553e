"""OpenVINO's compiled models kept on disk, so that a second run of the same model at the same size
skips the compile (about 2 s of a one-frame run at 256x512 on a 2-core CPU).

OpenVINO's own model cache (``CACHE_DIR``) writes one blob per compiled model, named by its hash of
the graph. It rebuilds a blob that is truncated or not a blob at all, but loads one whose bytes were
changed inside as it is (measured: a flipped byte in the weights loads, ``LOADED_FROM_CACHE``), so
its folder is never trusted alone:

- one folder per model (the SHA-256 of its ONNX bytes), device, precision and input size, under the
  user's cache folder (``$XDG_CACHE_HOME`` or ``~/.cache``, then ``stereorisk/openvino``);
  ``STEREORISK_OPENVINO_CACHE`` names another root, ``off`` disables the cache;
- the folders are the user's own and writable by nobody else (0700), else the cache is not used;
- after a compile the SHA-256 of every blob is written beside it (``sha256.json``); before one, a
  folder whose blobs do not match it (changed, foreign, half-written) is emptied and rebuilt.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import stat
from pathlib import Path
from typing import Any

DIGESTS = "sha256.json"


def cache_root() -> Path | None:
    """The root of the compiled-model cache, None when ``STEREORISK_OPENVINO_CACHE=off``."""
    override = os.environ.get("STEREORISK_OPENVINO_CACHE", "")
    if override.lower() == "off":
        return None
    if override:
        return Path(override)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "stereorisk" / "openvino"


def model_digest(data: bytes) -> str:
    """The name of one model's folder: the SHA-256 of its ONNX bytes (computed once per runner)."""
    return hashlib.sha256(data).hexdigest()[:32]


def cache_folder(digest: str, device: str, precision: str, shape: tuple[int, ...]) -> Path | None:
    """The folder of one model (:func:`model_digest`), device, precision and input shape ``[B,3,H,W]``."""
    root = cache_root()
    if root is None:
        return None
    size = "x".join(str(int(v)) for v in shape)
    return root / digest / f"{device.lower()}-{precision}-{size}"


def _private(folder: Path, root: Path) -> bool:
    """Create ``folder`` (0700) and say whether it and every folder up to ``root`` is ours and
    writable by nobody else."""
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        for p in (folder, *[q for q in folder.parents if q == root or root in q.parents]):
            st = p.lstat()
            if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
                return False
    except OSError:
        return False
    return True


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _blobs(folder: Path) -> dict[str, str]:
    return {p.name: _digest(p) for p in sorted(folder.iterdir()) if p.is_file() and p.name != DIGESTS}


def _verified(folder: Path) -> bool:
    """True when the folder is empty or holds exactly the blobs its digests name, unchanged."""
    files = [p for p in folder.iterdir() if p.name != DIGESTS]
    if not files:
        return True
    try:
        recorded = json.loads((folder / DIGESTS).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(recorded, dict) and recorded == _blobs(folder)


def _empty(folder: Path) -> None:
    for p in folder.iterdir():
        with contextlib.suppress(OSError):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()


def compile_cached(core: Any, model: Any, device: str, config: dict[str, Any], folder: Path | None) -> tuple[Any, bool]:
    """``(compiled model, loaded from the cache)``: ``core.compile_model(model, device, config)``
    through the verified cache ``folder`` (None, or a folder that is not private: no cache)."""
    root = cache_root()
    if folder is None or root is None or not _private(folder, root):
        return core.compile_model(model, device, config), False
    if not _verified(folder):
        _empty(folder)
    try:
        compiled = core.compile_model(model, device, {**config, "CACHE_DIR": str(folder)})
    except Exception:  # noqa: BLE001 - a cache OpenVINO cannot use: compile without it
        _empty(folder)
        return core.compile_model(model, device, config), False
    try:
        loaded = bool(compiled.get_property("LOADED_FROM_CACHE"))
    except Exception:  # noqa: BLE001 - an OpenVINO without the property
        loaded = False
    if not loaded:
        tmp = folder / f".{DIGESTS}.{os.getpid()}"
        try:
            tmp.write_text(json.dumps(_blobs(folder)))
            os.replace(tmp, folder / DIGESTS)
        except OSError:
            with contextlib.suppress(OSError):
                tmp.unlink()
    return compiled, loaded
