"""What a refused model file raises, and the size no model file of ours exceeds."""

from __future__ import annotations

from stereorisk.errors import StereoRiskError

MAX_MODEL_BYTES = 2 << 30  # protobuf's own 2 GiB limit; a larger "model" is not one we wrote


class ModelFileError(StereoRiskError):
    """A model file that is refused before it is run; the message says why."""


class CorruptModelFile(ModelFileError):
    """Bytes that are not a well-formed model file at all (truncated, another format)."""
