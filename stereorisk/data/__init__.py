"""Stereo datasets in their real on-disk layouts, and the generators: procedural synthetic scenes,
pairs made from single photographs (photopairs) and their training mix (mixed).

Every dataset returns a dict of numpy arrays: ``left``, ``right`` uint8 RGB ``[H,W,3]``; ``disp``
float32 ``[H,W]`` in full-resolution pixels; ``valid`` bool ``[H,W]`` (ground truth present and
usable); ``noc`` bool ``[H,W]`` where the dataset provides a non-occluded mask; ``name`` (str).

May import: the basics (``stereorisk.io``, ``config``) and numpy/OpenCV; no torch, and no other
layer (the networks, training, runtime, evaluation, camera).
"""

from stereorisk.data.base import DatasetLayoutError, GeneratedStereo, StereoDataset
from stereorisk.data.eth3d import ETH3D
from stereorisk.data.folder import FolderStereo
from stereorisk.data.kitti import KITTI2012, KITTI2015
from stereorisk.data.middlebury import Middlebury
from stereorisk.data.sceneflow import SceneFlow
from stereorisk.data.mixed import MixedScenes
from stereorisk.data.photopairs import PhotoPairConfig, PhotoStereo, render_pair
from stereorisk.data.synthetic import SyntheticConfig, SyntheticStereo, render_scene

DATASETS = {
    "sceneflow": SceneFlow,
    "kitti15": KITTI2015,
    "kitti12": KITTI2012,
    "middlebury": Middlebury,
    "eth3d": ETH3D,
    "synthetic": SyntheticStereo,
    "folder": FolderStereo,  # a user's own data (ROOT/left, right, disp)
}

__all__ = [
    "DATASETS",
    "ETH3D",
    "FolderStereo",
    "KITTI2012",
    "KITTI2015",
    "DatasetLayoutError",
    "GeneratedStereo",
    "Middlebury",
    "MixedScenes",
    "PhotoPairConfig",
    "PhotoStereo",
    "SceneFlow",
    "StereoDataset",
    "SyntheticConfig",
    "SyntheticStereo",
    "render_pair",
    "render_scene",
]
