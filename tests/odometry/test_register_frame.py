"""register_frame: one frame against one keyframe snapshot, by the front end's own tracking
(what loop-closure verification and relocalisation call)."""

import cv2
import numpy as np
import pytest
from wall_views import K, wall_view

from iloco.geometry import invert_pose, rotation_angle
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig, register_frame
from iloco.types import RgbdFrame

#: Within this of the truth (m, deg): the front end's own tracking is a few mm and a
#: tenth of a degree off on these views.
TOLERANCE_M = 0.01
TOLERANCE_DEG = 0.3


def _snapshot(frame: RgbdFrame):
    """The keyframe snapshot the front end hands out for ``frame`` as its first keyframe."""
    estimate = RgbdOdometry(fallback=None).process(frame)
    assert estimate is not None and estimate.keyframe and estimate.snapshot is not None
    return estimate.snapshot


def _error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    err = invert_pose(T_true) @ T_est
    return float(np.linalg.norm(err[:3, 3])), float(np.degrees(rotation_angle(err[:3, :3])))


@pytest.mark.parametrize("guided", [False, True])
@pytest.mark.parametrize("tx", [0.1, 0.8])
def test_a_view_along_the_wall_is_registered_at_its_true_pose(tx, guided):
    """The keyframe at 0 m along a textured wall 2 m ahead, the frame ``tx`` m further
    (0.8 m: 200 px, 70 % overlap): the pose of the frame in the keyframe is the step,
    found over the whole picture without a guess and around a guess 5 cm off with one."""
    snapshot = _snapshot(RgbdFrame(0.0, K, *wall_view(0.0)))
    T_true = np.eye(4)
    T_true[0, 3] = tx
    guess = None
    if guided:
        guess = T_true.copy()
        guess[0, 3] += 0.05
    reg = register_frame(RgbdFrame(1.0, K, *wall_view(tx)), snapshot, RgbdVoConfig(), guess)
    assert reg is not None
    dist, angle = _error(reg.T_kf_from_frame, T_true)
    assert dist <= TOLERANCE_M and angle <= TOLERANCE_DEG, (dist, angle)
    assert reg.method == "vo" and reg.info["guided"] is guided
    assert reg.inliers >= RgbdVoConfig().min_inliers
    cov = reg.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


@pytest.mark.parametrize(
    ("i", "j"),
    [(75, 90), (195, 210)],
    ids=["walking step 0.27 m, 1.9 deg", "turn on the spot, 13 deg"],
)
def test_steps_of_the_simulated_walk_are_registered_at_their_true_pose(simulated_frames, i, j):
    """Two frames of the simulated room loop 0.5 s apart: the registration agrees with the
    ground truth within 2 cm / 0.5 deg (the front end's own measured motion is checked
    alike in test_rgbd_vo), without a guess and from a guess 2 cm and 0.6 deg off."""
    from iloco.geometry import se3_exp

    frames, reference = simulated_frames("room-loop", duration=10.0)
    times = reference.timestamps

    def true_pose(k):
        return reference.poses[int(np.argmin(np.abs(times - frames[k].t)))]

    T_true = invert_pose(true_pose(i)) @ true_pose(j)
    snapshot = _snapshot(frames[i])
    off = T_true @ se3_exp(np.array([0.0, 0.01, 0.0, 0.02, 0.0, 0.0]))
    for guess in (None, off):
        reg = register_frame(frames[j], snapshot, RgbdVoConfig(), guess)
        assert reg is not None
        assert reg.info["guided"] is (guess is not None)
        dist, angle = _error(reg.T_kf_from_frame, T_true)
        assert dist <= 0.02 and angle <= 0.5, (guess is None, dist, angle)


def test_an_unrelated_picture_is_not_registered():
    """Another texture, same depth: no pose, guessed or not."""
    snapshot = _snapshot(RgbdFrame(0.0, K, *wall_view(0.0)))
    rng = np.random.default_rng(11)
    tex = rng.integers(0, 256, (360 // 6, 640 // 6), dtype=np.uint8)
    tex = cv2.GaussianBlur(cv2.resize(tex, (640, 360), interpolation=cv2.INTER_CUBIC), (3, 3), 0)
    other = RgbdFrame(1.0, K, np.repeat(tex[:, :, None], 3, axis=2), wall_view(0.0)[1])
    assert register_frame(other, snapshot, RgbdVoConfig()) is None
    assert register_frame(other, snapshot, RgbdVoConfig(), np.eye(4)) is None


def test_a_frame_or_keyframe_without_colour_is_not_registered():
    colour, depth = wall_view(0.0)
    snapshot = _snapshot(RgbdFrame(0.0, K, colour, depth))
    depth_only = RgbdFrame(1.0, K.scaled(320, 180), None, depth)
    assert register_frame(depth_only, snapshot, RgbdVoConfig()) is None
