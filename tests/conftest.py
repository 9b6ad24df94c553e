"""Fixtures several test modules share. A module that needs another kind of the same fixture defines
its own, which takes precedence (tests/test_export.py trains its ``ckpt`` for 20 steps)."""

from __future__ import annotations

import os
from pathlib import Path

# The suite runs in pytest-xdist workers (pyproject's addopts: one per CPU, whole modules each, so a
# module's fixtures are built once): each worker's PyTorch / OpenMP threads get its share of the
# cores, set before torch is imported, and the commands a test starts inherit it. 2 workers of 1
# thread beat 1 of 2 on a 2-core machine: much of the suite is Python, process start-up and I/O.
_workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _workers > 1:
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // _workers)))
if "PYTEST_XDIST_WORKER" in os.environ:
    # xdist gives its workers COLUMNS=80 / LINES=24, which the CLI honours (cli/common.py): tables
    # and long paths would wrap as they do in no terminal a user has; without them the CLI prints
    # as it does to any pipe or file (tests/test_cli_usability.py sets COLUMNS where it tests it)
    os.environ.pop("COLUMNS", None)
    os.environ.pop("LINES", None)

import pytest  # noqa: E402 - after the thread count above

from . import fixtures  # noqa: E402


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    """A random-weight ``tiny`` checkpoint (seed 0), one per test module, each in a folder of its own
    so that what one module exports beside it never meets another module's files."""
    return fixtures.tiny_checkpoint(tmp_path_factory.mktemp("tiny") / "tiny.pt")


@pytest.fixture(autouse=True, scope="session")
def _no_openvino_cache():
    """OpenVINO's compiled-model cache off for the suite (the commands the tests start inherit the
    variable): nothing goes to the user's cache, and a suite compiles each model about once, so the
    cache's writes are only a cost (measured: test_interval + test_int8 82 s without, 103 s with).
    tests/test_ov_cache.py turns it on in a folder of its own."""
    if "STEREORISK_OPENVINO_CACHE" not in os.environ:
        os.environ["STEREORISK_OPENVINO_CACHE"] = "off"
    # --device auto's measurement (runtime.autopick) would time every model a test opens on two
    # runtimes; the suite keeps the vendor rule and tests/test_autopick.py measures
    os.environ.setdefault("STEREORISK_AUTO_MEASURE", "off")
    yield
