"""stereorisk: the Stereo Risk (ICML 2024) stereo network — train, evaluate, export, deploy.

Sub-packages by layer, each importing only those below it (checked by import-linter, the contract
in pyproject.toml): ``evaluation`` > ``camera`` > ``train`` > ``runtime`` > ``nn`` | ``data`` > the
basics at this level (``io``, ``colormap``, ``modelfile``, ``limits``, ``matching``, ``holefill``) >
``config`` | ``errors``. ``stereorisk.export`` and ``stereorisk.cli`` sit above them all.

``import stereorisk`` imports no torch: the network names below load on first use (PEP 562), so the
runtime path (``stereorisk infer`` / ``eval`` / ``submit`` with an ``.onnx`` model) runs on an install
without PyTorch (``pip install ".[cpu]"`` or ``".[gpu]"``; training and export: add ``train``).
"""

import os
from importlib import import_module

# OpenCV reads its decoder limit once, when cv2 loads: set it here, in the package's first import,
# before any stereorisk module (doctor, data, submit ...) imports cv2. A backstop: every image is
# also checked from its header first (io.declared_image_size). A user's own setting wins.
OPENCV_MAX_PIXELS = 100_000_000
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(OPENCV_MAX_PIXELS))

from importlib.metadata import PackageNotFoundError, version  # noqa: E402 - after the OpenCV limit above

from stereorisk.config import PAD_MULTIPLE, PRESETS, ModelConfig, get_config  # noqa: E402

try:
    __version__ = version("stereorisk")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

_LAZY = {  # name -> module that defines it (each imports torch, but Predictor: loaded lazily to keep start-up short)
    "Predictor": "stereorisk.runtime.predict",
    "StereoRisk": "stereorisk.nn.model", "build_model": "stereorisk.nn.networks", "model_from_config": "stereorisk.nn.model",
    "expectation": "stereorisk.nn.risk", "l1_risk": "stereorisk.nn.risk",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'stereorisk' has no attribute {name!r}")


__all__ = [
    "PAD_MULTIPLE",
    "PRESETS",
    "ModelConfig",
    "Predictor",
    "StereoRisk",
    "__version__",
    "build_model",
    "expectation",
    "get_config",
    "l1_risk",
    "model_from_config",
]
