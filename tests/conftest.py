"""Fixtures several test modules share. A module that needs another kind of the same fixture defines
its own, which takes precedence (tests/test_export.py trains its ``ckpt`` for 20 steps)."""

from __future__ import annotations

from pathlib import Path

import pytest

from . import fixtures


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A random-weight ``tiny`` checkpoint (seed 0), one per test module, each in a folder of its own
    so that what one module exports beside it never meets another module's files."""
    return fixtures.tiny_checkpoint(tmp_path_factory.mktemp("tiny") / "tiny.pt")
