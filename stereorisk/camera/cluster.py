"""Deprecated: ``infer --ray``'s code is the package :mod:`stereorisk.camera.ray` (one module per
idea); every public name imports from there. This path works for one release."""

from __future__ import annotations

import warnings

from stereorisk.camera.ray import *  # noqa: F403 - the old path's names
from stereorisk.camera.ray import __all__  # noqa: F401

warnings.warn("stereorisk.camera.cluster is deprecated: import from stereorisk.camera.ray", DeprecationWarning, stacklevel=2)
