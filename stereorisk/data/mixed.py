"""A training set that mixes the two generators: synthetic scenes and photo pairs (issue 34).

Item ``i`` is photo pair ``i`` with probability ``photo_share`` (drawn from
``default_rng([seed, i, 34])``), else synthetic scene ``i``: still a pure function of
``(seed, index)``, and each generator's item ``i`` is the one it would give alone.
"""

from __future__ import annotations

import numpy as np

from stereorisk.errors import StereoRiskError
from stereorisk.data.base import Sample
from stereorisk.data.photopairs import PhotoStereo
from stereorisk.data.synthetic import SyntheticStereo


class MixedScenes:
    """``length`` scenes of which a share ``photo_share`` (0-1) are photo pairs."""

    name = "mixed"

    def __init__(self, synthetic: SyntheticStereo, photos: PhotoStereo, photo_share: float, seed: int) -> None:
        if not 0.0 <= photo_share <= 1.0:
            raise StereoRiskError(f"photo_share must be in [0, 1], got {photo_share}")
        if len(synthetic) != len(photos):
            raise StereoRiskError("the two generators must have one length")
        self.synthetic, self.photos, self.photo_share, self.seed = synthetic, photos, photo_share, seed

    def __len__(self) -> int:
        return len(self.synthetic)

    def is_photo(self, i: int) -> bool:
        """Whether item ``i`` is a photo pair."""
        return bool(np.random.default_rng([self.seed, int(i) % len(self), 34]).random() < self.photo_share)

    def __getitem__(self, i: int) -> Sample:
        return (self.photos if self.is_photo(i) else self.synthetic)[i]
