"""A long textured wall seen from along it: synthetic views for the tracking-loss tests."""

from __future__ import annotations

import cv2
import numpy as np

from iloco.types import Intrinsics

K = Intrinsics(500.0, 500.0, 319.5, 179.5, 640, 360)


def wall_view(tx: float) -> tuple[np.ndarray, np.ndarray]:
    """Colour and depth of a long textured wall 2 m ahead, seen from ``tx`` metres along it."""
    rng = np.random.default_rng(3)
    tex = rng.integers(0, 256, (360 // 8, 4000 // 8), dtype=np.uint8)
    tex = cv2.GaussianBlur(cv2.resize(tex, (4000, 360), interpolation=cv2.INTER_CUBIC), (3, 3), 0)
    shift = K.fx * tx / 2.0  # pixels the picture moves for tx at 2 m
    M = np.float32([[1, 0, -(shift + 200)], [0, 1, 0]])
    grey = cv2.warpAffine(tex, M, (K.width, K.height), flags=cv2.INTER_LINEAR)
    return np.repeat(grey[:, :, None], 3, axis=2), np.full((180, 320), 2.0, np.float32)
