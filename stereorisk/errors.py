"""The library's one error type, and one-line messages from exceptions.

Every error the library raises on purpose (a bad file, a size that does not fit, an unavailable
device, a model that is not ours) is a :class:`StereoRiskError`; anything else that escapes is a
bug. The CLI prints a ``StereoRiskError`` as one line (exit 1) and reports any other exception as a
bug. ``StereoRiskError`` derives from ``ValueError`` so that code written against the releases
before it (``except ValueError``) keeps catching what it caught.

Imports nothing but the standard library, so every layer may use it (the torch-free runtime
without pulling in OpenCV).
"""

from __future__ import annotations


class StereoRiskError(ValueError):
    """A problem with what the user handed the library (files, sizes, options, devices); its
    message is meant to be read by the user and says what to do."""


def one_line(exc: BaseException, limit: int = 200, last: bool = False) -> str:
    """The first (``last``: the last; OpenCV puts its reason there) non-empty line of an
    exception's message (its type name if it has none), cut to ``limit`` characters; for messages
    that libraries raise with several lines (onnxruntime's stack dumps, zlib's and OpenCV's
    reports)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[-1 if last else 0] if lines else type(exc).__name__)[:limit]


__all__ = ["StereoRiskError", "one_line"]
