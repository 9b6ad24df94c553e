"""Deprecated: this module is :mod:`stereorisk.evaluation.kitti` (issue 52: the submission modules are named for
their benchmarks). Its names import from there, with a ``DeprecationWarning``, for one release."""

from stereorisk.moved import forwarder

__getattr__ = forwarder(__name__)
