"""One-line messages from exceptions that libraries raise with several lines (onnxruntime's
stack dumps, zlib's and OpenCV's reports). Imports nothing but the standard library, so every
layer may use it (the torch-free runtime without pulling in OpenCV)."""

from __future__ import annotations


def one_line(exc: BaseException, limit: int = 200, last: bool = False) -> str:
    """The first (``last``: the last; OpenCV puts its reason there) non-empty line of an
    exception's message (its type name if it has none), cut to ``limit`` characters."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[-1 if last else 0] if lines else type(exc).__name__)[:limit]
