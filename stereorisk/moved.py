"""Old import paths of moved names, kept one release: a module's ``__getattr__`` (PEP 562) that
imports the name from where it lives now, with a ``DeprecationWarning`` naming the new path.

The new home is imported by name (``importlib``) only when an old path is used, so a shim in a lower
layer (``stereorisk.camera.infer``, whose code moved up to ``stereorisk.infer``) adds no import
to the layer graph that import-linter checks.
"""

from __future__ import annotations

import warnings
from importlib import import_module
from typing import Any, Callable


MOVED = {  # old module -> {new module: the names that moved there, space-separated}
    "stereorisk.camera.infer": {
        "stereorisk.pairs": "IMAGE_SUFFIXES PairError NoMorePairs Pair find_pairs read_pair declared_pair_size",
        "stereorisk.infer.outputs": "FORMATS GEOMETRY_FORMATS OUTPUT_NAMES COMPANIONS Geometry output_paths sparsify check_targets write_outputs iter_existing",
        "stereorisk.infer.processing": "scaled_size adapted",
        "stereorisk.infer.loop": "RunStats run_pairs",
    },
    "stereorisk.camera.processing": {
        "stereorisk.infer.processing": "InferSettings Written PairProcessor",
    },
    "stereorisk.camera.video": {
        "stereorisk.pairs.video": "VIDEO_SUFFIXES MAX_FRAMES MIN_FRAME_BYTES VideoError is_video frame_size video_pairs first_frame FrameRange open_range",
        "stereorisk.infer.outputs": "ColourVideo",
    },
    "stereorisk.camera.rig": {
        "stereorisk.camera.rigfiles": "RIG_FIELDS check_rig_size read_rig read_kalibr ZED_RESOLUTIONS read_zed",
    },
    "stereorisk.evaluation.submit": {
        "stereorisk.evaluation.kitti": "Benchmark BENCHMARKS SubmissionError find_test_folder list_test_pairs SubmissionZip MAX_ZIP_BYTES MAX_MEMBER_BYTES MAX_INFLATED_BYTES MAX_MAP_PIXELS zip_entry_count open_zip max_entries Finding validate_zip",
    },
    "stereorisk.evaluation.leaderboard": {
        "stereorisk.evaluation.middlebury_eth3d": "MIDDLEBURY_TRAINING MIDDLEBURY_TEST MIDDLEBURY_WEIGHTS ETH3D_TRAINING ETH3D_TEST RESOLUTIONS ALG_NAME MAX_ZIP_BYTES MAX_MEMBER_BYTES MAX_INFLATED_BYTES MAX_MAP_PIXELS MAX_TIME_BYTES Scene middlebury_scenes eth3d_scenes check_official middlebury_members eth3d_members encode_pfm parse_pfm parse_time format_time LeaderboardZip validate_zip MAX_LEADERBOARD_ENTRIES",
    },
    "stereorisk.camera.cluster": {
        "stereorisk.infer.ray": "IMAGE_BATCH MANIFEST MANIFEST_KIND STORE_TIMEOUT_S VIDEO_CHUNK ClusterError ClusterJob ClusterSummary Manifest Pool Store fetch image_rows infer_on_ray is_uri pair_rows plan_pool require_ray run_on_ray uri_pairs video_rows",
    },
}


def forwarder(old: str) -> Callable[[str], Any]:
    """``__getattr__`` for the module ``old`` whose names went elsewhere (:data:`MOVED`)."""
    moved = {name: new for new, names in MOVED[old].items() for name in names.split()}

    def __getattr__(name: str) -> Any:
        if name not in moved:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        warnings.warn(f"{old}.{name} moved to {moved[name]}.{name}; import it from there (the old path goes in the "
                      "next release)", DeprecationWarning, stacklevel=2)
        return getattr(import_module(moved[name]), name)

    return __getattr__
