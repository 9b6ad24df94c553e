"""stereorisk: the Stereo Risk (ICML 2024) stereo network — train, evaluate, export, deploy."""

from importlib.metadata import PackageNotFoundError, version

from .config import PRESETS, ModelConfig, get_config
from .model import PAD_MULTIPLE, StereoRisk, build_model, model_from_config
from .risk import expectation, l1_risk

try:
    __version__ = version("stereorisk")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "PAD_MULTIPLE",
    "PRESETS",
    "ModelConfig",
    "StereoRisk",
    "__version__",
    "build_model",
    "expectation",
    "get_config",
    "l1_risk",
    "model_from_config",
]
