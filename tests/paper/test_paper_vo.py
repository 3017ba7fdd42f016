"""The paper's visual odometry: FLANN-LSH ratio matches and RANSAC + SVD on depth-lifted ORB."""

import numpy as np
import pytest

from iloco.geometry import make_pose
from iloco.paper.visual_odometry import (
    PaperFrame,
    estimate_motion,
    frame_features,
    orb_extractor,
    plausible_step,
    ratio_matches,
)


def _rotation_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def test_ratio_matches_pair_each_descriptor_with_its_noisy_copy() -> None:
    rng = np.random.default_rng(1)
    train = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    order = rng.permutation(300)
    query = train[order].copy()
    # Flip 8 of the 256 bits of each copy: far nearer its original than any other descriptor.
    for row in query:
        row[rng.choice(32, 8, replace=False)] ^= 1
    pairs = ratio_matches(query, train, ratio=0.75)
    assert len(pairs) >= 270  # LSH is approximate: a few may find no second neighbour
    assert np.all(order[pairs[:, 0]] == pairs[:, 1])


def test_estimate_motion_recovers_a_known_transform_through_outliers() -> None:
    rng = np.random.default_rng(2)
    n = 200
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    points_b = rng.uniform([-1.5, -1, 1], [1.5, 1, 4], (n, 3))
    T = make_pose(_rotation_z(4.0), np.array([0.05, -0.02, 0.03]))
    points_a = points_b @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.003, (n, 3))
    points_a[:50] += rng.uniform(-0.5, 0.5, (50, 3))  # a quarter are wrong depths
    points_a[rng.choice(n, 10, replace=False)] = np.nan  # and some have none
    a = PaperFrame(0.0, descriptors, points_a)
    b = PaperFrame(0.1, descriptors.copy(), points_b)
    motion, n_matches = estimate_motion(a, b, rng=np.random.default_rng(0))
    assert motion is not None and n_matches >= 190
    assert np.linalg.norm(motion.T_a_from_b[:3, 3] - T[:3, 3]) < 0.003
    R_err = motion.T_a_from_b[:3, :3].T @ T[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.2
    assert 130 <= motion.inliers <= 150  # the 140 good ones with depth, give or take the noise


def test_estimate_motion_refuses_too_few_inliers() -> None:
    rng = np.random.default_rng(3)
    descriptors = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    a = PaperFrame(0.0, descriptors, rng.uniform(1, 3, (40, 3)))
    b = PaperFrame(0.1, descriptors.copy(), rng.uniform(1, 3, (40, 3)))  # no common motion
    motion, n_matches = estimate_motion(a, b, min_inliers=10, rng=np.random.default_rng(0))
    assert motion is None and n_matches > 10  # matched, but to no one motion


@pytest.fixture(scope="module")
def room(simulated_frames):
    return simulated_frames("room-loop", duration=10.0)


def test_rendered_frame_pairs_give_the_true_motion_within_the_depth_noise(room) -> None:
    """On the simulator's lit room, a third of a second apart (10 frames, 13 cm walked on
    average): a single 3D-3D fit carries the depth noise (0.5 cm + 0.5 % of range per pixel)
    in full, measured 1.5 cm median here, so the tolerance is 3 cm median."""
    frames, reference = room
    orb = orb_extractor(500)
    errors = []
    for k in range(60, 290, 10):
        a, b = frames[k], frames[k + 10]
        motion, _ = estimate_motion(frame_features(a, orb), frame_features(b, orb))
        assert motion is not None
        Ta = reference.poses[np.argmin(np.abs(reference.timestamps - a.t))]
        Tb = reference.poses[np.argmin(np.abs(reference.timestamps - b.t))]
        truth = np.linalg.inv(Ta) @ Tb
        errors.append(np.linalg.norm(motion.T_a_from_b[:3, 3] - truth[:3, 3]))
    assert np.median(errors) < 0.03


def test_a_step_no_hand_could_make_is_implausible() -> None:
    dt = 1 / 30
    walk = make_pose(_rotation_z(3.0), np.array([0.04, 0.0, 0.0]))  # 1.2 m/s, 90 deg/s
    flip = make_pose(_rotation_z(175.0), np.array([0.01, 0.0, 0.0]))  # RANSAC's planar flip
    jump = make_pose(np.eye(3), np.array([0.0, 0.0, 0.5]))  # 15 m/s
    assert plausible_step(walk, dt, 3.0, 6.0)
    assert not plausible_step(flip, dt, 3.0, 6.0) and not plausible_step(jump, dt, 3.0, 6.0)
    # Jittered stamps: a step 1 ms after the last is judged over 1/60 s, not 1 ms.
    assert plausible_step(make_pose(np.eye(3), np.array([0.03, 0.0, 0.0])), 0.001, 3.0, 6.0)
