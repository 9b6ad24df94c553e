"""Deprecated: this module's names moved to :mod:`stereorisk.infer.loop`, :mod:`stereorisk.infer.outputs`, :mod:`stereorisk.infer.processing`, :mod:`stereorisk.pairs`
(issue 52: ``camera/`` holds calibration, rigs and doctor; inference is :mod:`stereorisk.infer`).
The old path works for one release, with a ``DeprecationWarning``."""

from stereorisk.moved import forwarder

__getattr__ = forwarder(__name__)
