"""The shared dataset bases: an index of per-sample files checked complete at construction
(:class:`StereoDataset`), and a generator's scenes as a function of (seed, index) (:class:`GeneratedStereo`)."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.io import _imread, declared_pair_size, read_pfm

Sample = dict[str, Any]


class DatasetLayoutError(StereoRiskError):
    """A dataset folder that is missing or incomplete; the message names the first missing file."""


class StereoDataset:
    """Base class: subclasses build ``self.files`` (one dict of paths per sample) and implement ``load``.

    A plain map-style dataset (``__len__`` / ``__getitem__``): ``torch.utils.data.DataLoader`` takes
    it as it is, and evaluation needs no torch.

    Args:
        root: the dataset's root folder.
        transform: optional callable applied to each sample dict (e.g. training augmentation).
    """

    name = "dataset"
    layout = ""  # the expected layout, shown in errors

    def __init__(self, root: str | Path, transform: Callable[[Sample], Sample] | None = None) -> None:
        self.root = Path(root)
        self.transform = transform
        if not self.root.is_dir():
            self.fail(f"dataset folder {self.root} does not exist")
        self.files: list[dict[str, Path]] = self.index()
        if not self.files:
            self.fail(f"no samples found under {self.root}")
        for sample in self.files:  # a half-complete download fails here, not mid-training
            for path in sample.values():
                if isinstance(path, Path) and not path.is_file():
                    self.fail(f"missing {path.relative_to(self.root) if path.is_relative_to(self.root) else path} under {self.root}")

    def fail(self, what: str) -> None:
        """Raise a one-line :class:`DatasetLayoutError` with the expected layout."""
        raise DatasetLayoutError(f"{self.name}: {what} (expected {self.layout})")

    def index(self) -> list[dict[str, Path]]:
        """One dict of file paths per sample, sorted; the ``left`` key is the sample's name source."""
        raise NotImplementedError

    def load(self, files: dict[str, Path]) -> Sample:
        """Read one sample's files into the sample dict (see :mod:`stereorisk.data`)."""
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.files)

    def declared_size(self, i: int) -> tuple[int, int]:
        """``(height, width)`` px of sample ``i``'s left image from its file's header, nothing decoded
        (:func:`~stereorisk.io.declared_image_size`: the file and pixel caps apply): what the
        evaluation checks a model's memory against before it reads the pair. A ``StereoRiskError`` (one
        line) where the right image declares another size."""
        files = self.files[i]
        return declared_pair_size(files["left"], files["right"])

    def __getitem__(self, i: int) -> Sample:
        files = self.files[i]
        sample = self.load(files)
        sample.setdefault("name", files["left"].stem)
        return self.transform(sample) if self.transform else sample


def check_choice(what: str, value: str, allowed: tuple[str, ...]) -> str:
    """``value`` if it is one of ``allowed``, else a one-line ``StereoRiskError`` naming the choices."""
    if value not in allowed:
        raise StereoRiskError(f"{what} must be {' or '.join(repr(a) for a in allowed)}, got {value!r}")
    return value


def finite_mask(disp: np.ndarray, max_disp: float | None = None) -> np.ndarray:
    """``valid`` for float ground truth: finite, > 0 (0 and inf mean unknown) and below ``max_disp``."""
    valid = np.isfinite(disp) & (disp > 0)
    if max_disp is not None:
        valid &= disp < max_disp
    return valid


def load_pfm_ground_truth(sample: Sample, disp_path: Path, nocc_path: Path) -> Sample:
    """Middlebury / ETH3D ground truth: ``disp0GT.pfm`` (inf = unknown) and ``mask0nocc.png``
    (255 = non-occluded) into ``sample``'s ``disp``, ``valid`` and ``noc``."""
    sample["disp"] = read_pfm(disp_path)
    sample["valid"] = finite_mask(sample["disp"])
    sample["noc"] = (_imread(nocc_path, cv2.IMREAD_GRAYSCALE) == 255) & sample["valid"]
    return sample


class GeneratedStereo:
    """``length`` generated pairs: item ``i`` is ``render(config, default_rng([seed, i]))``, named
    ``<prefix>_<seed>_<index>``. Any integer index is accepted (taken modulo ``length``), so
    samplers may use a running counter. Subclasses set ``config_class``, ``render`` and ``prefix``;
    ``overrides`` replace fields of ``config`` (default: ``config_class()``)."""

    name = "generated"
    prefix = "generated"
    config_class: type = object

    @staticmethod
    def render(cfg: Any, rng: np.random.Generator) -> Sample:  # pragma: no cover - abstract
        raise NotImplementedError

    def __init__(self, length: int = 10_000, *, seed: int = 0, config: Any = None,
                 transform: Callable[[Sample], Sample] | None = None, **overrides: Any) -> None:
        if length < 1:
            raise StereoRiskError(f"length must be >= 1, got {length}")
        base = config or self.config_class()
        self.config = self.config_class(**{**asdict(base), **overrides}) if overrides else base
        self.length, self.seed, self.transform = length, seed, transform

    def __len__(self) -> int:
        return self.length

    def __iter__(self):
        # Explicit, since __getitem__ accepts every integer: the default protocol would never stop.
        return (self[i] for i in range(self.length))

    def __getitem__(self, i: int) -> Sample:
        i = int(i) % self.length
        sample = type(self).render(self.config, np.random.default_rng([self.seed, i]))
        sample["name"] = self.sample_name(i)
        return self.transform(sample) if self.transform else sample

    def sample_name(self, i: int) -> str:
        """Pair ``i``'s name, ``<prefix>_<seed>_<index>``: what ``eval`` reports and what
        ``stereorisk synthetic`` names its files, so maps predicted from those files score."""
        return f"{self.prefix}_{self.seed}_{int(i) % self.length:06d}"
