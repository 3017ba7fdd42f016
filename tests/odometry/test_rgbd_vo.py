"""RGB-D visual odometry: features, depth lookup, and whole runs against ground truth."""

from dataclasses import replace

import numpy as np
import pytest

from iloco.eval import evaluate, relative_errors
from iloco.geometry import invert_pose, rotation_angle
from iloco.odometry import Odometry, TrackingState
from iloco.odometry.features import (
    LshIndex,
    MatchConfig,
    OrbConfig,
    OrbExtractor,
    grid_cap,
    guided_match,
    match,
    match_candidates,
)
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig, depth_at
from iloco.odometry.settings import config_for_source
from iloco.types import Intrinsics, RgbdFrame


def _texture(h=360, w=640, seed=0):
    rng = np.random.default_rng(seed)
    import cv2

    img = rng.integers(0, 256, (h // 8, w // 8), dtype=np.uint8)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (3, 3), 0)


# -- features ----------------------------------------------------------------------------


def test_orb_features_are_spread_over_the_grid():
    gray = _texture()
    # A much busier left half: without the grid cap it would take most features.
    gray[:, :320] = np.clip(gray[:, :320].astype(int) * 3 - 200, 0, 255).astype(np.uint8)
    config = OrbConfig(n_features=400, grid=(8, 4), clahe_clip=None)
    feats = OrbExtractor(config).detect(gray)
    cells = (feats.uv[:, 0] // 80).astype(int) + 8 * (feats.uv[:, 1] // 90).astype(int)
    counts = np.bincount(cells, minlength=32)
    assert counts.max() <= int(np.ceil(400 / 32))
    assert (counts > 0).sum() >= 28
    assert feats.descriptors.shape == (len(feats), 32)


def test_lsh_matching_with_ratio_and_mutual_check_finds_a_shift():
    gray = _texture()
    shifted = np.roll(gray, (7, -12), axis=(0, 1))
    ex = OrbExtractor(OrbConfig(n_features=600, clahe_clip=None))
    a, b = ex.detect(gray), ex.detect(shifted)
    pairs = match(b.descriptors, LshIndex(a.descriptors))
    assert len(pairs) > 150
    # np.roll wraps the picture around: shifts are modulo its size.
    d = (b.uv[pairs[:, 0]] - a.uv[pairs[:, 1]] - [-12, 7] + [320, 180]) % [640, 360] - [320, 180]
    good = np.linalg.norm(d, axis=1) < 3.0
    assert good.mean() > 0.95
    # One-to-one: no keyframe feature is used twice.
    assert len(np.unique(pairs[:, 1])) == len(pairs)


def test_candidate_matching_applies_ratio_and_mutual_checks():
    rng = np.random.default_rng(0)
    train = rng.integers(0, 256, (3, 32), dtype=np.uint8)
    query = train[[0, 1, 1]].copy()
    query[2, :4] ^= 0xFF  # a worse copy of train 1
    qi = np.array([0, 0, 1, 2, 2])
    tj = np.array([0, 2, 1, 1, 2])
    pairs = match_candidates(query, train, qi, tj, MatchConfig(ratio=0.8))
    # Query 2 loses the mutual check to query 1 for train 1.
    assert sorted(map(tuple, pairs)) == [(0, 0), (1, 1)]


def test_guided_match_equals_candidate_matching_over_every_pair_in_the_gate():
    """The compiled guided matcher against the plain one fed all pairs within the gate."""
    rng = np.random.default_rng(1)
    n, m, gate = 900, 700, 25.0
    uv = rng.uniform(0, 640, (n, 2)) * [1, 360 / 640]
    desc = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    owner = rng.permutation(n)[:m]
    train = desc[owner].copy()
    train ^= ((rng.random((m, 32)) < 0.06) * rng.integers(1, 256, (m, 32))).astype(np.uint8)
    pred = uv[owner] + rng.normal(0, 6, (m, 2))
    pred[:15] = np.nan  # behind the camera
    pairs = guided_match(uv, desc, pred, train, gate, MatchConfig())
    ok = np.isfinite(pred).all(axis=1)
    near = np.linalg.norm(uv[:, None] - pred[None], axis=2) < gate
    near[:, ~ok] = False
    qi, tj = np.nonzero(near)
    expected = match_candidates(desc, train, qi, tj, MatchConfig())
    assert len(pairs) > 0.8 * m
    assert sorted(map(tuple, pairs)) == sorted(map(tuple, expected))
    assert np.mean(owner[pairs[:, 1]] == pairs[:, 0]) > 0.99


def test_grid_cap_keeps_the_strongest_per_cell():
    uv = np.array([[10.0, 10], [20, 20], [30, 30], [600, 300], [610, 310]])
    response = np.array([1.0, 3.0, 2.0, 0.5, 0.1], np.float32)
    keep = grid_cap(uv, response, (640, 360), (2, 2), n_features=8)  # cap 2 per cell
    assert list(keep) == [1, 2, 3, 4]


# -- depth at keypoints --------------------------------------------------------------------


def _plane_frame(colour_size=(640, 360), depth_size=(320, 180)):
    K = Intrinsics(500.0, 500.0, 319.5, 179.5, *colour_size)
    D = K.scaled(*depth_size)
    v, u = np.mgrid[0 : depth_size[1], 0 : depth_size[0]]
    # A plane z = 2 + 0.5 x (slanted), expressed per depth pixel: z (1 - 0.5 xn) = 2.
    xn = (u - D.cx) / D.fx
    depth = (2.0 / (1.0 - 0.5 * xn)).astype(np.float32)
    depth[:, 150:153] = np.nan  # a hole
    conf = np.full(depth.shape, 2, np.uint8)
    conf[100:, :] = 0
    colour = np.zeros((colour_size[1], colour_size[0], 3), np.uint8)
    return RgbdFrame(0.0, K, colour, depth, conf), K


def test_depth_maps_through_intrinsics_across_resolutions():
    frame, K = _plane_frame()
    uv = np.array([[100.0, 50.0], [500.5, 120.0], [303.0, 60.0], [400.0, 300.0]])
    z = depth_at(uv, K, frame, RgbdVoConfig())
    xn = (uv[:, 0] - K.cx) / K.fx
    expected = 2.0 / (1.0 - 0.5 * xn)
    assert np.allclose(z[:2], expected[:2], rtol=2e-3)
    assert np.isnan(z[2])  # beside the hole: no depth
    assert np.isnan(z[3])  # low confidence


def test_a_frame_that_moved_reports_the_true_motion_on_a_synthetic_scene():
    """Two renders of a textured plane: VO recovers the motion between them."""
    import cv2

    K = Intrinsics(500.0, 500.0, 319.5, 179.5, 640, 360)
    tex = _texture(720, 1280, seed=3)

    def render(tx):
        # A fronto-parallel wall at 2 m, camera moved by tx along x: the picture shifts.
        shift = -500.0 * tx / 2.0
        M = np.float32([[1, 0, shift - 320], [0, 1, -180]])
        img = cv2.warpAffine(tex, M, (640, 360), flags=cv2.INTER_LINEAR)
        rgb = np.repeat(img[:, :, None], 3, axis=2)
        depth = np.full((180, 320), 2.0, np.float32)
        return rgb, depth

    vo = RgbdOdometry(fallback=None)
    for i, tx in enumerate([0.0, 0.02, 0.04]):
        rgb, depth = render(tx)
        est = vo.process(RgbdFrame(i / 30, K, rgb, depth))
    assert est.state is TrackingState.OK
    assert np.allclose(est.T_world_from_cam[:3, 3], [0.04, 0, 0], atol=2e-3)
    assert np.degrees(rotation_angle(est.T_world_from_cam[:3, :3])) < 0.1
    cov = est.covariance
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > 0
    # What a live viewer reads: this frame's inliers in colour pixels, the map in the world.
    pixels = vo.last_inlier_pixels
    assert pixels is not None and pixels.shape == (est.inliers, 2)
    assert np.all((pixels >= 0) & (pixels < [640, 360]))
    points = vo.map_points_world()
    assert points.ndim == 2 and points.shape[1] == 3 and len(points) >= est.inliers
    assert np.allclose(points[:, 2], 2.0, atol=0.01)  # the wall


# -- whole runs -----------------------------------------------------------------------------


def _nearest(times, t):
    return int(np.argmin(np.abs(times - t)))


def _run(vo, events):
    estimates = [vo.process(e) for e in events]
    return [e for e in estimates if e is not None]


@pytest.fixture(scope="module")
def room_loop(simulated_frames):
    return simulated_frames("room-loop", duration=10.0)


def test_room_loop_vo_accuracy(room_loop):
    """10 s of the simulated room loop: ATE <= 2 cm, drift <= 4 % per 0.5 m, never lost."""
    frames, reference = room_loop
    vo = RgbdOdometry(fallback=None)
    assert isinstance(vo, Odometry)
    estimates = _run(vo, frames)
    assert len(estimates) == len(frames)
    assert all(e.state in (TrackingState.OK, TrackingState.INITIALISING) for e in estimates)
    ev = evaluate(reference, vo.trajectory())
    ate = float(np.sqrt(np.mean(ev.ate_translation**2)))
    drift = relative_errors(ev.reference, ev.aligned, 0.5, "m").drift_percent
    assert ate <= 0.02, ate
    assert drift <= 4.0, drift
    # Keyframe tracking: far fewer keyframes than frames, each estimate says its keyframe.
    keyframes = [e for e in estimates if e.keyframe]
    assert 3 <= len(keyframes) < len(frames) / 4
    tracked = [e for e in estimates if e.state is TrackingState.OK]
    assert all(e.ref_t is not None and e.ref_t <= e.t for e in tracked)
    assert all(e.inliers >= vo.config.min_inliers for e in tracked)
    # The reported motion from the keyframe agrees with the truth (a few mm, a few 0.1 deg).
    times = reference.timestamps
    for e in tracked[::10]:
        i, j = _nearest(times, e.ref_t), _nearest(times, e.t)
        true_rel = invert_pose(reference.poses[i]) @ reference.poses[j]
        err = invert_pose(true_rel) @ e.T_ref_from_cam
        assert np.linalg.norm(err[:3, 3]) < 0.02
        assert np.degrees(rotation_angle(err[:3, :3])) < 0.5


def test_tracking_loss_is_reported_and_recovers(room_loop):
    """Blank frames (lens covered) in the middle: LOST with a reason, then RECOVERED."""
    frames, reference = room_loop
    K = frames[0].intrinsics
    blank = np.full((K.height, K.width, 3), 20, np.uint8)
    events = list(frames[60:120])
    for k in range(6):
        t = frames[119].t + (k + 1) * 0.001
        d = np.full(frames[0].depth.shape, np.nan, np.float32)
        events.append(RgbdFrame(t, K, blank, d))
    events += frames[121:180]
    vo = RgbdOdometry(replace(RgbdVoConfig(), reinit_after=5.0), fallback=None)
    estimates = _run(vo, events)
    lost = [e for e in estimates if e.state is TrackingState.LOST]
    assert len(lost) == 6
    assert all("texture" in e.info["reason"] or "match" in e.info["reason"] for e in lost)
    recovered = [e for e in estimates if e.state is TrackingState.RECOVERED]
    assert len(recovered) == 1
    ev = evaluate(
        reference,
        vo.trajectory().select(np.array([e.state is not TrackingState.LOST for e in estimates])),
    )
    assert float(np.sqrt(np.mean(ev.ate_translation**2))) <= 0.02


def test_depth_only_frames_without_fallback_are_reported_lost(room_loop):
    frames, _ = room_loop
    vo = RgbdOdometry(fallback=None)
    assert vo.process(frames[0]).state is TrackingState.INITIALISING
    f = frames[1]
    depth_only = RgbdFrame(f.t, f.depth_intrinsics, None, f.depth, f.confidence)
    est = vo.process(depth_only)
    assert est is not None and est.state is TrackingState.LOST
    assert "no colour" in est.info["reason"]
    assert vo.last_inlier_pixels is None  # nothing tracked by vision in this frame


def test_a_fallback_bridges_frames_vision_cannot_track(room_loop):
    frames, reference = room_loop
    calls = []

    def oracle(ref_frame, cur_frame, T_init):
        """A perfect aligner: the true motion between the two frames."""
        times = reference.timestamps
        i, j = _nearest(times, ref_frame.t), _nearest(times, cur_frame.t)
        calls.append(cur_frame.t)
        return invert_pose(reference.poses[i]) @ reference.poses[j], np.eye(6) * 1e-6, {}

    vo = RgbdOdometry(fallback=oracle)
    events = []
    for k, f in enumerate(frames[:90]):
        colourless = 30 <= k < 40
        events.append(
            RgbdFrame(f.t, f.depth_intrinsics, None, f.depth, f.confidence) if colourless else f
        )
    estimates = _run(vo, events)
    assert len(calls) == 10
    assert all(e.state is not TrackingState.LOST for e in estimates)
    assert all(e.info["method"] == "fallback" for e in estimates[30:40])
    ev = evaluate(reference, vo.trajectory())
    assert float(np.sqrt(np.mean(ev.ate_translation**2))) <= 0.01


# -- real recordings ----------------------------------------------------------------------


def test_3dscanner_vo_with_icp_fallback_against_arkit(shared_data):
    """Real iPhone: colour every 3rd frame, depth at ~5.8 Hz; ATE vs ARKit <= 4 cm."""
    from iloco.sources.registry import open_source

    source = open_source(shared_data("iphone-3dscanner-head"))
    vo = RgbdOdometry()
    if not vo.has_fallback:
        pytest.skip("iloco.odometry.icp is not available: no ICP fallback")
    _run(vo, source.events())
    ev = evaluate(source.reference(), vo.trajectory())
    assert len(ev.reference) >= 40
    ate = float(np.sqrt(np.mean(ev.ate_translation**2)))
    assert ate <= 0.04, ate


def _kinect_step_errors(
    shared_data, lost: list[int] | None = None, **changes
) -> list[tuple[float, float]]:
    """The front end on the five Kinect frames: each step's error against pose.txt (m, deg).

    The configuration is what ``iloco run`` gives this source (:func:`config_for_source`:
    its frame times are nominal, 1/30 s for steps of up to 0.7 m, so no speed check), with
    ``changes`` (``n_features`` goes to the ORB configuration). No frame may be lost, unless
    ``lost`` is given: the lost frames' indices are then put in it."""
    from iloco.sources.registry import open_source

    source = open_source(
        shared_data("kinect-rgbd-5"), fx=518.0, fy=519.0, cx=325.5, cy=253.5, depth_scale=1000
    )
    config = config_for_source(source.metadata)
    if "n_features" in changes:
        config = replace(config, orb=replace(config.orb, n_features=changes.pop("n_features")))
    vo = RgbdOdometry(replace(config, **changes))
    estimates = _run(vo, source.events())
    lost_now = [i for i, e in enumerate(estimates) if e.state is TrackingState.LOST]
    if lost is None:
        assert not lost_now, lost_now
    else:
        lost.extend(lost_now)
    est, ref = vo.trajectory().poses, source.reference().poses
    assert len(est) == len(ref) == 5
    errors = []
    for i in range(4):
        true_step = invert_pose(ref[i]) @ ref[i + 1]
        err = invert_pose(true_step) @ (invert_pose(est[i]) @ est[i + 1])
        angle = float(np.degrees(rotation_angle(err[:3, :3])))
        errors.append((float(np.linalg.norm(err[:3, 3])), angle))
    return errors


def test_kinect_relative_poses(shared_data):
    """Five Kinect frames with wide baselines, at the defaults: each step within 6 cm /
    1.5 deg of pose.txt.

    The 640x480 pictures have depth on 68 % of their pixels and overlap by 30-75 %: at the
    default 1000 features the 0.7 m steps leave 13-18 inliers (fewer than ``min_inliers``)
    and vision fails; the dense retry (3000 features in frame and keyframe) tracks them.
    Measured (cm / deg, steps 0-3): 2.7 / 1.04, 2.3 / 0.75, 2.3 / 0.47, 1.7 / 0.23
    (without the retry: 39.9 / 25.0, 73.1 / 6.5, 72.5 / 7.3, 23.1 / 3.9, three frames
    lost). Retry factors 2.5-5 pass; at 2 step 0 has 37 inliers, weak, and depth ICP
    replaces it (8.7 cm / 2.9 deg: see the xfail below). pose.txt is itself off on step 0:
    the margin there is the joint solve's, while PnP alone is 4.8 cm from it."""
    for i, (dist, angle) in enumerate(_kinect_step_errors(shared_data)):
        assert dist <= 0.06, (i, dist, angle)
        assert angle <= 1.5, (i, dist, angle)


def test_kinect_fails_at_the_defaults_without_the_dense_retry(shared_data):
    """The retry is what tracks the wide steps: without it frames 2-4 are lost and every
    step is off by more than 20 cm."""
    lost: list[int] = []
    errors = _kinect_step_errors(shared_data, lost, retry_features_factor=1.0)
    assert lost == [2, 3, 4]
    assert all(dist > 0.2 for dist, _ in errors), errors


def test_kinect_relative_poses_at_3000_features_without_the_retry(shared_data):
    """3000 features everywhere (no retry needed): each step within 6 cm / 1.5 deg.

    Measured (step 0 / worst of steps 1-3): 2500 features 2.9 cm 1.09 deg / 2.4 cm
    0.74 deg; 3000 features 2.7 cm 1.04 deg / 2.3 cm 0.75 deg. From 3500 features on,
    tracking failed: the prediction (nominal times: the camera at rest) is wrong by the
    whole step, yet the denser features fill its 30 px windows with 40+ wrong matches, so
    guided matching is taken and whole-picture matching never tried (the dense retry tries
    both)."""
    errors = _kinect_step_errors(shared_data, n_features=3000, retry_features_factor=1.0)
    for i, (dist, angle) in enumerate(errors):
        assert dist <= 0.06, (i, dist, angle)
        assert angle <= 1.5, (i, dist, angle)


def test_kinect_steps_after_the_turn_with_fewer_features(shared_data):
    """Steps 1-3 (0.73, 0.73, 0.23 m; 4-7 deg) within 6 cm / 1.5 deg at 2000 features
    (dense retry off).

    Here vision's step 0 is weak (37 inliers) and depth ICP from the prediction, held near
    it by the motion model, disagreed and replaced it with a pose that had not moved: every
    later frame was then matched against frame 0 across 0.7-1.1 m and lost. ICP started
    from vision's pose as well, and re-tracking against the previous frame, keep them."""
    errors = _kinect_step_errors(shared_data, n_features=2000, retry_features_factor=1.0)
    for i in (1, 2, 3):
        assert errors[i][0] <= 0.06, (i, errors)
        assert errors[i][1] <= 1.5, (i, errors)


@pytest.mark.xfail(
    strict=True,
    reason="at 2000 features step 0 (0.41 m, 25 deg turn, 32 % depth overlap) comes out "
    "8.7 cm / 2.9 deg from pose.txt: vision's 37 inliers disagree with depth ICP (chi2 11038 "
    "from the prediction, 340 from vision's own pose), whose fit replaces it. pose.txt does "
    "not fit the images on this step: on the 119 essential-matrix inliers its rotation and "
    "direction leave 5.2 px Sampson error (no depth used) where the images' own fit leaves "
    "0.5 px; PnP, ICP and pose.txt are 6-12 cm apart. Depth is registered (its edges sit 3 px "
    "from colour edges at every depth) and a camera offset would have to be 13 cm",
)
def test_kinect_turn_with_fewer_features(shared_data):
    """Kinect step 0 (the 25 deg turn) within 6 cm / 1.5 deg of pose.txt at 2000 features
    (dense retry off)."""
    errors = _kinect_step_errors(shared_data, n_features=2000, retry_features_factor=1.0)
    assert errors[0][0] <= 0.06, errors
    assert errors[0][1] <= 1.5, errors
