"""What every part of an ``infer --ray`` run shares: its error, the URI test, the Ray import and the run's constants."""

from __future__ import annotations

import os
import re
from pathlib import Path

from stereorisk.errors import StereoRiskError


MANIFEST = "infer-manifest.json"
MANIFEST_KIND = "stereorisk infer --ray manifest"
IMAGE_BATCH = 4  # image pairs per actor task (see _run)
FLUSH_S = 2.0  # how often the manifest is rewritten while results arrive
_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class ClusterError(StereoRiskError):
    """A Ray run that cannot start or go on (no Ray, a manifest of another job, unreachable storage)."""


def is_uri(path: str | os.PathLike) -> bool:
    """True for ``scheme://...`` (an object store or a ``file://`` URI), False for a plain path."""
    return bool(_URI.match(str(path)))


def require_ray():
    """The ``ray`` module with Ray Data, or a :class:`ClusterError` saying how to install it."""
    try:
        import ray
        import ray.data  # Ray Data is a part of ray[data]
    except ImportError:
        raise ClusterError("`ray` needs Ray Data, which the base install leaves out: pip install 'stereorisk[ray]'") from None
    return ray


def _read_regular(path: Path, limit: int) -> bytes:
    """At most ``limit`` bytes of ``path``, a regular file only: a link to a device (``/dev/zero``) or a
    FIFO (which would block) is a :class:`ClusterError`; the file is opened non-blocking and checked
    after opening, so it cannot be swapped between the check and the read."""
    import stat

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as exc:
        raise ClusterError(f"{path}: cannot be read ({exc.strerror})") from None
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ClusterError(f"{path}: not a regular file (a device, a FIFO or a folder); not a manifest stereorisk wrote")
        return f.read(limit)
