"""Synthetic trajectories for the tests of the metrics and the eval command."""

from __future__ import annotations

import numpy as np

from iloco.geometry import invert_pose, make_pose, se3_exp
from iloco.types import Trajectory


def walk_loop(duration: float = 60.0, rate: float = 30.0, speed: float = 0.7) -> Trajectory:
    """A camera carried around a rounded 4 x 3 m rectangle at walking speed, 1.4 m high.

    The camera (OpenCV axes) looks along the direction of travel, z-up world.
    """
    t = np.arange(0.0, duration, 1.0 / rate)
    a, b, n = 2.0, 1.5, 6.0  # superellipse half-axes (m) and exponent: a rounded rectangle
    # Arc length of the superellipse, to walk it at constant speed.
    phi = np.linspace(0.0, 2 * np.pi, 20001)

    def curve(p: np.ndarray) -> np.ndarray:
        c, s = np.cos(p), np.sin(p)
        return np.stack(
            [a * np.sign(c) * np.abs(c) ** (2 / n), b * np.sign(s) * np.abs(s) ** (2 / n)]
        )

    xy = curve(phi)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=1), axis=0))])
    s = (speed * t) % arc[-1]
    p = np.interp(s, arc, phi)
    pos = curve(p).T
    ahead = curve(np.interp((s + 0.3) % arc[-1], arc, phi)).T
    heading = np.arctan2(ahead[:, 1] - pos[:, 1], ahead[:, 0] - pos[:, 0])
    bob = 0.02 * np.sin(2 * np.pi * 2.0 * t)
    poses = np.empty((len(t), 4, 4))
    for k in range(len(t)):
        forward = np.array([np.cos(heading[k]), np.sin(heading[k]), 0.0])
        left = np.array([-forward[1], forward[0], 0.0])
        # Camera axes in the world: x right (-left), y down (-z), z forward.
        R = np.stack([-left, np.array([0.0, 0.0, -1.0]), forward], axis=1)
        poses[k] = make_pose(R, [pos[k, 0], pos[k, 1], 1.4 + bob[k]])
    return Trajectory(t, poses)


def drifting_odometry(truth: Trajectory, seed: int = 0, drift: float = 0.01) -> Trajectory:
    """Chain the true relative motions with noise scaled to the step, as odometry does."""
    rng = np.random.default_rng(seed)
    poses = [truth.poses[0].copy()]
    bias = rng.normal(0.0, drift / np.sqrt(3.0), 3)  # a systematic part, as real VO has
    for k in range(1, len(truth)):
        step = invert_pose(truth.poses[k - 1]) @ truth.poses[k]
        length = float(np.linalg.norm(step[:3, 3]))
        noise = np.concatenate(
            [
                rng.normal(0.0, 0.002 * length + 1e-4, 3),
                bias * length + rng.normal(0, 0.2 * drift * length, 3),
            ]
        )
        poses.append(poses[-1] @ step @ se3_exp(noise))
    # Time stamps of a real estimate never line up exactly with the reference.
    return Trajectory(truth.timestamps + 0.002, np.array(poses))
