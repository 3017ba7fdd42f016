"""Depth ICP: exact on analytic scenes, honest about one plane, accurate on real and simulated
walks."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.geometry import invert_pose, make_pose, rotation_angle, se3_log, so3_exp
from iloco.odometry.base import Odometry, TrackingState
from iloco.odometry.icp import DepthIcpOdometry, IcpConfig, icp_align
from iloco.types import Intrinsics, RgbdFrame

K = Intrinsics(250.0, 250.0, 159.5, 89.5, 320, 180)


def planes_depth(planes: list[tuple[np.ndarray, float]], T_world_from_cam: np.ndarray):
    """Depth seen from ``T_world_from_cam`` of the nearest of the planes ``n . x = d``
    (world frame), NaN where none is in front: an exact depth map, no renderer needed."""
    v, u = np.mgrid[0 : K.height, 0 : K.width].astype(float)
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], axis=-1)
    R, t = T_world_from_cam[:3, :3], T_world_from_cam[:3, 3]
    depth = np.full(u.shape, np.inf)
    for n, d in planes:
        n = np.asarray(n, float)
        n_c = R.T @ n  # the plane in camera coordinates: n_c . x = d - n . t
        d_c = d - n @ t
        with np.errstate(divide="ignore", invalid="ignore"):
            z = d_c / (rays @ n_c)
        z[~(z > 0)] = np.inf
        depth = np.minimum(depth, z)
    depth[~np.isfinite(depth)] = np.nan
    return depth.astype(np.float32)


#: Inside a 4 x 3 x 2.5 m box: the camera (OpenCV axes) looks along world +x at a corner.
BOX = [
    ([1.0, 0, 0], 2.5),
    ([-1.0, 0, 0], 1.5),
    ([0, 1.0, 0], 1.2),
    ([0, -1.0, 0], 1.8),
    ([0, 0, 1.0], 1.0),
    ([0, 0, -1.0], 1.5),
]
#: Camera axes in world coordinates: x right = -y, y down = -z, z forward = +x, turned a bit
#: so that three walls, floor and ceiling are in view.
R_LOOK = np.column_stack([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]]) @ so3_exp([0.15, 0.35, 0.0])
T_REF = make_pose(R_LOOK, [0.0, 0.0, 0.0])
MOTION = make_pose(so3_exp([0.01, -0.03, 0.02]), [0.03, -0.01, 0.05])  # T_ref_from_cur


def _error(T_est, T_true) -> tuple[float, float]:
    E = invert_pose(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def test_recovers_a_known_motion_in_a_box():
    ref = planes_depth(BOX, T_REF)
    cur = planes_depth(BOX, T_REF @ MOTION)
    res = icp_align(ref, K, cur, K, np.eye(4))
    dist, ang = _error(res.T_ref_from_cur, MOTION)
    assert res.ok and not res.degenerate
    assert dist < 1e-3 and ang < 0.02
    assert res.rmse < 1e-3
    assert res.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.covariance) > 0)


def test_noisy_depth_and_confidence():
    """Gaussian depth noise (5 mm + 0.5 % as the simulator's LiDAR), a quarter of the pixels
    marked doubtful and some with no confidence: still millimetres and a tenth of a degree."""
    rng = np.random.default_rng(3)

    def noisy(d):
        out = d + (0.005 + 0.005 * d) * rng.standard_normal(d.shape).astype(np.float32)
        conf = rng.choice(np.array([0, 1, 2], np.uint8), d.shape, p=[0.05, 0.25, 0.7])
        return out.astype(np.float32), conf

    ref, ref_c = noisy(planes_depth(BOX, T_REF))
    cur, cur_c = noisy(planes_depth(BOX, T_REF @ MOTION))
    res = icp_align(ref, K, cur, K, np.eye(4), ref_c, cur_c)
    dist, ang = _error(res.T_ref_from_cur, MOTION)
    assert dist < 5e-3 and ang < 0.15


def test_one_plane_is_degenerate_and_keeps_the_prediction():
    """A single wall: translation along it and rotation about its normal are unobservable.
    They must be reported and left at the initial guess, not fitted to noise."""
    wall = [([1.0, 0, 0], 2.0)]
    T_ref = make_pose(np.column_stack([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]]))
    # Towards the wall by 5 cm (observable) and 4 cm along it (not).
    motion = make_pose(so3_exp([0.02, 0.0, 0.0]), [0.04, 0.0, 0.05])
    ref = planes_depth(wall, T_ref)
    cur = planes_depth(wall, T_ref @ motion)
    guess = make_pose(t=[0.03, 0.0, 0.0])  # a prediction that got the sliding partly right
    res = icp_align(ref, K, cur, K, guess)
    assert res.degenerate and res.degenerate_directions.shape[0] == 3
    xi = se3_log(invert_pose(guess) @ res.T_ref_from_cur)
    # Camera x (along the wall) stays at the guess; z (towards it) is measured.
    assert abs(res.T_ref_from_cur[0, 3] - 0.03) < 2e-3
    assert abs(res.T_ref_from_cur[2, 3] - 0.05) < 2e-3
    assert abs(xi[2]) < 1e-3  # no roll about the wall's normal was invented
    # The reported uncertainty along the wall is large, across it small (the wall's normal
    # in the current camera's frame: the covariance is of a right perturbation).
    n_cur = res.T_ref_from_cur[:3, :3].T @ [0.0, 0.0, -1.0]
    along = np.cross(n_cur, [0.0, 1.0, 0.0])
    cov_v = res.covariance[3:, 3:]
    assert np.sqrt(n_cur @ cov_v @ n_cur) < 0.01
    assert np.sqrt(along @ cov_v @ along) > 0.1


def test_a_corridor_is_degenerate_along_its_axis():
    corridor = [([0, 1.0, 0], 1.0), ([0, -1.0, 0], 1.0), ([0, 0, 1.0], 1.2), ([0, 0, -1.0], 1.4)]
    T_ref = make_pose(np.column_stack([[0, -1.0, 0], [0, 0, -1.0], [1.0, 0, 0]]))
    motion = make_pose(t=[0.0, 0.0, 0.1])  # walking down the corridor (camera z = world x)
    ref = planes_depth(corridor, T_ref)
    cur = planes_depth(corridor, T_ref @ motion)
    res = icp_align(ref, K, cur, K, make_pose(t=[0.0, 0.0, 0.08]))
    assert res.degenerate
    # The free direction is camera z (roll about the axis, only weakly held by the narrow
    # view of the walls, may be flagged too).
    assert np.linalg.norm(res.degenerate_directions[:, 5]) > 0.99
    assert abs(res.T_ref_from_cur[2, 3] - 0.08) < 1e-3  # kept at the prediction


def test_odometry_on_a_synthetic_walk_in_the_box():
    """Twenty frames moving and turning inside the box: frame-to-keyframe tracking stays
    within millimetres of the truth."""
    odo = DepthIcpOdometry()
    assert isinstance(odo, Odometry)
    step = make_pose(so3_exp([0.0, 0.01, 0.002]), [0.01, 0.0, 0.02])
    T = T_REF.copy()
    truth = []
    for i in range(20):
        est = odo.process(RgbdFrame(i / 30.0, K, depth=planes_depth(BOX, T)))
        assert est is not None and est.state != TrackingState.LOST
        truth.append(invert_pose(T_REF) @ T)
        T = T @ step
    dist, ang = _error(odo.trajectory().poses[-1], truth[-1])
    assert dist < 5e-3 and ang < 0.1
    assert odo.counts["keyframes"] >= 2


def test_lost_when_depth_vanishes():
    odo = DepthIcpOdometry()
    odo.process(RgbdFrame(0.0, K, depth=planes_depth(BOX, T_REF)))
    empty = np.full((K.height, K.width), np.nan, np.float32)
    est = odo.process(RgbdFrame(1 / 30, K, depth=empty))
    assert est.state == TrackingState.LOST and "why" in est.info
    est = odo.process(RgbdFrame(2 / 30, K, depth=planes_depth(BOX, T_REF)))
    assert est.state == TrackingState.RECOVERED


def test_config_is_checked():
    with pytest.raises(ValueError):
        IcpConfig(robust="cauchy")
    with pytest.raises(ValueError):
        IcpConfig(levels=3, iterations=(4, 4))


def _run(frames) -> DepthIcpOdometry:
    odo = DepthIcpOdometry()
    for f in frames:
        odo.process(f)
    return odo


def test_real_lidar_walk_meets_the_ate_target(shared_data):
    """iphone-stray-16s: 14 s, 6 m of real LiDAR depth with long stretches of one wall.
    Open3D's frame-to-frame point-to-plane ICP gets 13.5 cm here; the target is 12 cm
    (measured: 6.4 cm)."""
    from iloco.eval import evaluate
    from iloco.sources.registry import open_source

    src = open_source(shared_data("iphone-stray-16s"))
    odo = _run(src.frames())
    result = evaluate(src.reference(), odo.trajectory()).as_dict()
    assert result["matched"] == 853
    assert result["ate"]["rmse"] <= 0.12
    assert result["ate_rotation_deg"]["rmse"] < 5.0
    assert odo.counts["lost"] == 0 and odo.counts["degenerate"] > 0  # the wall is flagged


def test_simulated_room_loop(simulated):
    """10 s of the simulated room loop (320x180 LiDAR, still start, a pan at a wall corner,
    where a frame sees one wall or two: degenerate). ATE under 2 cm (measured: 0.4 cm)."""
    from iloco.eval import evaluate
    from iloco.recording import SessionReader

    reader = SessionReader(simulated("room-loop", duration=10.0))
    frames = [e for e in reader.events(decode_video=False) if isinstance(e, RgbdFrame)]
    odo = _run(frames)
    result = evaluate(reader.reference(), odo.trajectory()).as_dict()
    assert result["matched"] == len(frames) == 300
    assert result["ate"]["rmse"] < 0.02
    assert odo.counts["degenerate"] > 30 and odo.counts["lost"] == 0
