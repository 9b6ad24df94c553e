"""Fixtures several test modules share. A module that needs another kind of the same fixture defines
its own, which takes precedence (tests/test_export.py trains its ``ckpt`` for 20 steps)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from . import fixtures


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A random-weight ``tiny`` checkpoint (seed 0), one per test module, each in a folder of its own
    so that what one module exports beside it never meets another module's files."""
    return fixtures.tiny_checkpoint(tmp_path_factory.mktemp("tiny") / "tiny.pt")


@pytest.fixture(autouse=True, scope="session")
def _openvino_cache_of_this_run(tmp_path_factory):
    """OpenVINO's compiled models go to a folder of this test run, not the user's cache (the
    commands the tests start inherit the variable)."""
    if "STEREORISK_OPENVINO_CACHE" not in os.environ:
        os.environ["STEREORISK_OPENVINO_CACHE"] = str(tmp_path_factory.mktemp("openvino-cache"))
    yield
