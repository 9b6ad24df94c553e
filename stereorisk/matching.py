"""Sparse feature matches of a stereo pair (OpenCV ORB with Lowe's ratio test): on a rectified pair
a match's vertical offset is ~0 and its horizontal offset ``x_left - x_right`` is the disparity.
What ``doctor`` checks a pair with and what the SGBM baseline fits its search range to; a basic
module (OpenCV and numpy only).
"""

from __future__ import annotations

import cv2
import numpy as np

RATIO = 0.75  # Lowe's ratio test
MIN_MATCHES = 20  # fewer and the geometric checks cannot tell
MAX_DY = 1.0  # px, median |vertical offset| of a rectified pair's matches


def gray(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def matches(left: np.ndarray, right: np.ndarray, features: int = 4000) -> np.ndarray:
    """``[M, 2]`` ``(dx, dy)`` = left minus right position (px) of ORB matches that pass the ratio test."""
    orb = cv2.ORB_create(features)
    kl, dl = orb.detectAndCompute(gray(left), None)
    kr, dr = orb.detectAndCompute(gray(right), None)
    if dl is None or dr is None or len(kl) < 2 or len(kr) < 2:
        return np.zeros((0, 2))
    pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(dl, dr, k=2)
    good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    return np.array([(kl[m.queryIdx].pt[0] - kr[m.trainIdx].pt[0], kl[m.queryIdx].pt[1] - kr[m.trainIdx].pt[1])
                     for m in good]).reshape(-1, 2)
