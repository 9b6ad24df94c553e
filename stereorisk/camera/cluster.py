"""Deprecated: ``infer --ray``'s code is the package :mod:`stereorisk.infer.ray` (one module per
idea); every public name of this path imports from there, with a ``DeprecationWarning``, for one release."""

from stereorisk.moved import forwarder

__getattr__ = forwarder(__name__)
