"""RGB-D VO through the simulator's ``textureless`` room (issue #5): plain walls, posters near
the corners. Vision alone loses track on the plain wall; depth ICP carries it, and frames
with only a few texture patches are solved jointly with the depth."""

import numpy as np
import pytest

from iloco.eval import evaluate
from iloco.odometry import TrackingState
from iloco.odometry.rgbd import RgbdOdometry

#: The first 10 s walk from the posters onto the plain wall and along it. Measured
#: (60 s session, first 10 s): 13.2 cm ATE before the joint solve, 4.9 cm with it. On this
#: 10 s session: 4.3 cm with the velocity fading to rest on the plain wall, 1.25 cm fading
#: toward the walk's mean velocity and fewer keyframes from weak frames.
DURATION = 10.0
ATE_TOLERANCE = 0.03


@pytest.fixture(scope="module")
def textureless(simulated_frames):
    return simulated_frames("textureless", duration=DURATION)


def test_textureless_vo_tracks_through_the_plain_wall(textureless):
    frames, reference = textureless
    vo = RgbdOdometry()
    estimates = [e for e in (vo.process(f) for f in frames) if e is not None]
    assert len(estimates) == len(frames)
    methods = [e.info.get("method") for e in estimates]
    # The plain wall is there: vision fails on some frames and depth ICP takes them.
    fallback = [e for e in estimates if e.info.get("method") == "fallback"]
    assert len(fallback) >= 30, methods.count("fallback")
    assert all(e.info.get("vision_failed") for e in fallback)
    # Frames with a few texture patches were solved with the depth as well.
    assert sum(bool(e.info.get("joint")) for e in estimates) >= 30
    # Any loss is reported with its reason.
    assert all(e.info.get("reason") for e in estimates if e.state is TrackingState.LOST)
    ev = evaluate(reference, vo.trajectory())
    ate = float(np.sqrt(np.mean(ev.ate_translation**2)))
    assert ate <= ATE_TOLERANCE, ate


def test_free_directions_are_those_the_alignment_left_uncertain():
    from iloco.odometry.motion_model import free_directions

    # A wall facing the camera: translation along it (x, y) and roll (about z) are free.
    cov = np.diag([1e-6, 1e-6, 0.5**2, 1e-6, 1.0, 1.0])
    P = free_directions(cov)
    np.testing.assert_allclose(P, np.diag([0, 0, 1.0, 0, 1.0, 1.0]), atol=1e-9)
    assert free_directions(np.eye(6) * 1e-6).sum() == 0
    assert free_directions(None) is None


def test_fading_moves_only_the_free_directions_toward_the_target():
    from iloco.odometry.motion_model import fade_toward, free_directions

    # A wall facing the camera leaves x, y translation and roll free; the walk toward it
    # (z) and the other turns were measured and must not fade.
    P = free_directions(np.diag([1e-6, 1e-6, 0.5**2, 1.0, 1.0, 1e-6]))
    velocity = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    target = np.array([9.0, 9.0, 0.1, 0.2, 0.1, 9.0])  # a mean walk along the wall
    out = fade_toward(velocity, target, P, 0.5)
    np.testing.assert_allclose(out, [0.1, 0.2, 0.2, 0.3, 0.3, 0.6], atol=1e-12)
    # Faded all the way, the free directions are the target's; toward rest, they stop.
    free = [2, 3, 4]
    np.testing.assert_allclose(fade_toward(velocity, target, P, 1.0)[free], target[free])
    np.testing.assert_allclose(fade_toward(velocity, np.zeros(6), P, 1.0)[free], 0, atol=1e-12)


def test_a_correction_after_a_predicted_pose_is_not_velocity():
    from iloco.geometry import se3_exp
    from iloco.odometry.motion_model import free_directions, step_velocity

    # The last pose faced a plain wall: roll (about z) and the slide along it (x, y) were
    # predicted. The next frame measures all six: its step walks 3 cm forward (z) at
    # 0.9 m/s and takes back 1 deg of roll and 1 cm of x the prediction got wrong.
    dt = 1.0 / 30.0
    P = free_directions(np.diag([1e-6, 1e-6, 0.5**2, 1.0, 1.0, 1e-6]))
    mean = np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.9])  # the walk: a slow turn, forward
    step = np.array([0.0, 0.05 * dt, np.radians(1.0), 0.01, 0.0, 0.9 * dt])
    T_last = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 0.5]))
    T_new = T_last @ se3_exp(step)
    xi = step_velocity(T_last, T_new, dt, P, mean)
    # Measured directions keep the step's velocity; the free ones take the mean's, not the
    # 30 deg/s and 0.3 m/s the correction would give.
    np.testing.assert_allclose(xi[[0, 1, 5]], [0.0, 0.05, 0.9], atol=1e-3)
    np.testing.assert_allclose(xi[[2, 3, 4]], mean[[2, 3, 4]], atol=1e-9)
    # Without a predicted pose before it, the step is the velocity.
    raw = step_velocity(T_last, T_new, dt, None, mean)
    assert abs(np.degrees(raw[2]) - 30.0) < 0.5 and abs(raw[3] - 0.3) < 0.01


def test_first_degenerate_pose_takes_the_mean_velocity_in_its_free_directions():
    from iloco.geometry import se3_exp, se3_log
    from iloco.odometry.motion_model import MotionModel
    from iloco.odometry.rgbd import RgbdVoConfig

    # The last measured frame turned about the optical axis at 0.5 rad/s (a noisy
    # estimate: the walk's mean roll rate is 0); ICP on a plain wall now kept that
    # prediction in roll and measured the rest (a step 3 cm forward, slightly off).
    dt = 1.0 / 30.0
    motion = MotionModel(RgbdVoConfig())
    motion.last_T = se3_exp(np.array([0.0, 0.3, 0.0, 1.0, 0.0, 2.0]))
    motion.velocity = np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.9])
    motion.mean_velocity = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.9])
    measured = np.array([0.0, 0.0, 0.5 * dt, 0.0, 0.0, 0.031])  # roll predicted, z measured
    T_icp = motion.last_T @ se3_exp(measured)
    cov = np.diag([1e-6, 1e-6, 0.5**2, 1e-6, 1e-6, 1e-6])
    T = motion.free_at_mean_velocity(T_icp, cov, np.eye(4), dt)  # keyframe at the origin
    step = se3_log(np.linalg.inv(motion.last_T) @ T)
    # Roll moved to the mean (none); what ICP measured stays.
    np.testing.assert_allclose(step, [0.0, 0.0, 0.0, 0.0, 0.0, 0.031], atol=1e-6)
