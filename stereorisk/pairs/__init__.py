"""Where stereo pairs come from: image files, folders and globs (:mod:`.files`) and videos
(:mod:`.video`). Nothing is decoded before the headers' sizes were checked.

Layer: imports only the basics (``io``, ``errors``); used by ``camera`` (calibration views),
``infer`` and ``evaluation`` (submissions). Inside it, ``video`` imports ``files``.
"""

from stereorisk.pairs.files import (GLOB_MAGIC, IMAGE_SUFFIXES, NoMorePairs, Pair, PairError, declared_pair_size,
                                    find_pairs, is_image, read_pair)
from stereorisk.pairs.video import (VIDEO_SUFFIXES, FrameRange, VideoError, first_frame, frame_size, is_video,
                                    open_range, video_pairs)

__all__ = ["GLOB_MAGIC", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES", "FrameRange", "NoMorePairs", "Pair", "PairError",
           "VideoError", "declared_pair_size", "find_pairs", "first_frame", "frame_size", "is_image", "is_video",
           "open_range", "read_pair", "video_pairs"]
