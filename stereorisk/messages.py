"""Deprecated: :func:`one_line` lives in :mod:`stereorisk.errors` (this path works for one release)."""

from __future__ import annotations

import warnings

from stereorisk.errors import one_line

warnings.warn("stereorisk.messages is deprecated: import one_line from stereorisk.errors", DeprecationWarning, stacklevel=2)

__all__ = ["one_line"]
