"""Compile the front ends' numba kernels before a live session, not during its first seconds.

With an empty numba cache (a fresh install, CI), the first frames through the VO and the ICP
pay for compilation: seconds in which a live session drops every colour frame. Running both
front ends over a few synthetic frames at start-up moves that cost to where nobody waits.
"""

from __future__ import annotations

import time

import numpy as np

from iloco.types import Intrinsics, RgbdFrame


def synthetic_frames(count: int = 3, width: int = 320, height: int = 180) -> list[RgbdFrame]:
    """A slowly sliding, textured view of a tilted plane: enough for ORB, PnP and ICP."""
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, size=(height // 4 + 2, width // 4 + 8), dtype=np.uint8)
    texture = np.kron(texture, np.ones((4, 4), dtype=np.uint8))
    k = Intrinsics(0.8 * width, 0.8 * width, (width - 1) / 2, (height - 1) / 2, width, height)
    v = np.arange(height, dtype=np.float32)[:, None]
    u = np.arange(width, dtype=np.float32)[None, :]
    depth = (1.5 + 0.002 * u + 0.001 * v).astype(np.float32)
    frames = []
    for i in range(count):
        grey = texture[:height, i : i + width]
        colour = np.repeat(grey[:, :, None], 3, axis=2).copy()
        frames.append(RgbdFrame(i / 30.0, k, colour, depth.copy()))
    return frames


def warm_up_front_ends() -> float:
    """Run the VO and the depth ICP over synthetic frames; the seconds it took."""
    from iloco.odometry.icp import DepthIcpOdometry
    from iloco.odometry.rgbd import RgbdOdometry

    start = time.perf_counter()
    frames = synthetic_frames()
    for odometry in (RgbdOdometry(), DepthIcpOdometry()):
        for frame in frames:
            odometry.process(frame)
    _warm_up_joint_refinement(frames)
    return time.perf_counter() - start


def _warm_up_joint_refinement(frames: list[RgbdFrame]) -> None:
    """The VO's joint visual + depth refinement runs only on keyframes that need it, which the
    synthetic frames never do: its kernels (the visual normal equations, and ICP's
    accumulation called from Python) are compiled here instead. Without this, the first run
    of ``iloco demo`` stalled about a second for them, ~3 s into the stream."""
    from iloco.odometry import icp
    from iloco.odometry.joint import VisualTerms, icp_depth_stages, visual_normal_equations

    K = np.array([[250.0, 0.0, 160.0], [0.0, 250.0, 90.0], [0.0, 0.0, 1.0]])
    X = np.array([[0.1, 0.0, 1.5], [-0.2, 0.1, 2.0], [0.0, -0.1, 1.0]])
    pixels = (X @ K.T)[:, :2] / X[:, 2:]
    visual_normal_equations(np.eye(4), VisualTerms.make(X, pixels, K, depths=X[:, 2]), 1.0)
    cfg = icp.IcpConfig()
    ref, cur = (icp.prepare(f.depth, f.intrinsics, f.confidence, cfg) for f in frames[:2])
    for terms, _ in icp_depth_stages(ref, cur, cfg):
        terms(np.eye(4))
