"""The online Slam object on a simulated session with the iLoco app's stamps, and its config."""

import numpy as np
import pytest
from pydantic import ValidationError

from iloco.config import SlamConfig, dump_config, load_config
from iloco.eval import evaluate
from iloco.recording import SessionReader
from iloco.slam import Slam
from iloco.types import Trajectory


@pytest.fixture(scope="module")
def room_loop_app(simulated):
    """10 s of room-loop, video and IMU stamped at send time, run through Slam once."""
    reader = SessionReader(simulated("room-loop", duration=10.0, timing="app"))
    slam = Slam(metadata=reader.metadata)
    emitted = []
    for event in reader.events():
        est = slam.process(event)
        if est is not None:
            emitted.append(est)
    slam.finish()
    return reader, slam, emitted


def test_time_offset_is_found_within_5_ms(room_loop_app):
    reader, slam, _ = room_loop_app
    truth = reader.metadata["camera_imu_offset_s"]  # 28.3 ms
    assert slam.time_offset is not None and slam.time_offset.ok
    summary = slam.summary()
    # Measured: 24.8 ms at start (after 4 s), 26.7 over all 10 s (the final outputs').
    assert abs(summary["time_offset_start_s"] - truth) < 0.005
    assert abs(slam.time_offset_refined.offset_s - truth) < 0.005
    assert summary["time_offset_applied_s"] == slam.offset_s == slam.time_offset_refined.offset_s
    assert slam.final_trajectory().meta["time_offset_s"] == slam.offset_s


def test_fused_beats_vision_alone(room_loop_app):
    """Measured on this 10 s session: VO 8.4 mm, fused final 7.1 mm (0.84x), online 9.0.
    Ten seconds is too short for the VO to drift much; the 60 s session's 0.6x is in
    ``bench/bench_fused.py`` (measured 1.8 cm against VO's 7.5, 0.24x)."""
    reader, slam, _ = room_loop_app
    ref = reader.reference()
    vo = slam.front_end.trajectory()  # the same front end, vision only, at its send stamps
    ate_vo = evaluate(ref, vo).as_dict()["ate"]["rmse"]
    final = slam.final_trajectory()
    online = slam.online_trajectory()
    ate_final = evaluate(ref, final).as_dict()["ate"]["rmse"]
    ate_online = evaluate(ref, online).as_dict()["ate"]["rmse"]
    assert ate_final <= 0.01
    assert ate_final <= 0.95 * ate_vo
    assert ate_online <= 0.015
    assert len(final) >= 0.9 * len(vo)


def test_outputs_are_causal_estimates_on_the_imu_clock(room_loop_app):
    reader, slam, emitted = room_loop_app
    frames = [e for e in emitted if e.info["phase"] != "imu"]
    assert len(frames) == slam.stats.frames
    phases = [e.info["phase"] for e in frames]
    assert phases[0] == "warmup" and phases[-1] == "fused"
    online = slam.online_trajectory()
    assert len(online) == len(frames)  # the IMU-rate estimates are not part of it
    assert np.all(np.diff(online.timestamps) > 0)
    assert online.meta["clock"] == "capture time on the IMU clock"
    # Gravity-removed input: the world is the frame of the first camera with IMU before it
    # (the first frame's capture time precedes the first IMU sample here; the phone is still).
    assert slam.gravity_removed and "first camera" in online.meta["world_frame"]
    np.testing.assert_allclose(online.poses[0], np.eye(4), atol=2e-3)
    assert slam.summary()["keyframes"] == slam.smoother.num_keyframes == len(slam.graph)


def test_add_loop_reaches_the_pose_graph(room_loop_app):
    _, slam, _ = room_loop_app
    before = slam.graph.num_loops
    i, j = 0, slam.smoother.num_keyframes - 1
    T_ij = np.linalg.inv(slam.graph.pose(i)) @ slam.graph.pose(j)
    slam.add_loop(i, j, T_ij, np.eye(6) * 1e-4)
    assert slam.graph.num_loops == before + 1


def test_config_overlay_and_dump(tmp_path):
    path = tmp_path / "my.yaml"
    path.write_text("smoother:\n  keyframe_interval_s: 0.2\ntime_offset:\n  mode: fixed\n")
    cfg = load_config(path)
    assert cfg.smoother.keyframe_interval_s == 0.2 and cfg.time_offset.mode == "fixed"
    assert cfg.smoother.lag_s == SlamConfig().smoother.lag_s
    assert load_config(None, {"front_end": "icp"}).front_end == "icp"
    round_trip = tmp_path / "dump.yaml"
    round_trip.write_text(dump_config(cfg))
    assert load_config(round_trip) == cfg
    path.write_text("smoother:\n  keyframe_evry: 5\n")
    with pytest.raises(ValidationError):
        load_config(path)


def test_the_live_pose_moves_at_imu_rate(room_loop_app):
    """Once fusing, every IMU sample gives a pose: the latest fused frame carried forward by
    the samples since, stamped with the sample's time. It is as accurate as the frames'
    (measured on this session: 8.2 mm ATE for both) and never goes into the trajectories."""
    reader, slam, emitted = room_loop_app
    imu = [e for e in emitted if e.info["phase"] == "imu"]
    fused = [e for e in emitted if e.info["phase"] == "fused"]
    assert len(imu) == slam.stats.imu_estimates
    assert len(imu) > 0.9 * 100 * (emitted[-1].t - fused[0].t)  # 100 Hz IMU
    assert all(e.state.value == "ok" for e in imu)
    t = np.array([e.t for e in imu])
    assert np.all(np.diff(t) > 0)

    def ate(estimates):
        times = np.array([e.t for e in estimates])
        poses = np.array([e.T_world_from_cam for e in estimates])
        return evaluate(reader.reference(), Trajectory(times, poses, {})).as_dict()["ate"]["rmse"]

    ate_imu, ate_frames = ate(imu), ate(fused)
    assert ate_imu <= ate_frames + 0.002
    assert ate_imu <= 0.012


def test_nothing_but_the_outputs_grows(room_loop_app):
    """Once fusing, the warm-up's buffers are gone and the look-ups are bounded by the lag,
    so a long session costs the same per update (bench/bench_long_walk.py runs 10 min)."""
    _, slam, _ = room_loop_app
    assert slam._frames == [] and slam._imu_log == []
    lag = slam.config.smoother.lag_s
    assert len(slam.fusion.kf_by_stamp) <= (lag + 1.0) / 0.09 + 2
    tracker = slam.timing.tracker
    assert len(tracker._imu_t) <= 2 * tracker._keep_s * 100 + 2
    assert len(tracker._frames) + len(tracker._pending) < 30


def _drift_from_first_pose(reference: Trajectory, estimate: Trajectory) -> np.ndarray:
    """Position errors (m) after putting the estimate's first pose on the reference's."""
    from iloco.eval.associate import matched_pair

    ref, est = matched_pair(reference, estimate)
    A = ref.poses[0] @ np.linalg.inv(est.poses[0])
    p = np.einsum("ij,nj->ni", A[:3, :3], est.poses[:, :3, 3]) + A[:3, 3]
    return np.linalg.norm(p - ref.poses[:, :3, 3], axis=1)


def test_euroc_static_start_drifts_under_5_mm(shared_data):
    """The 95 EuRoC images (4.7 s, the MAV standing with its rotors on: the platform moves
    2.3 mm): stereo-depth VO and the real IMU, fused from 1 s on (the offset is known, the
    stamps are capture times). Measured: online and final 2.65 mm at most (with 1 s
    smoother keyframes it was 17.5 mm online while a new keyframe started from the IMU's
    guess, see tests/backend/test_keyframe_initial_guess.py). The camera's
    extrinsics are not a symmetric rotation here, unlike the iPhone's, so this also checks
    that the start attitude uses T_cam_from_dev (with T_dev_from_cam it fell 150 m)."""
    from iloco.sources.euroc import EurocSource

    source = EurocSource(shared_data("euroc-v1_01-micro"))
    config = SlamConfig.model_validate({"time_offset": {"mode": "fixed"}})
    slam = Slam(config, metadata=source.metadata)
    last_frame = None
    for event in source.events():  # the images, and the IMU until just after the last one
        if not hasattr(event, "gyro"):
            last_frame = event.t
        elif last_frame is not None and event.t > last_frame + 0.2:
            break
        slam.process(event)
    slam.finish()
    assert slam.stats.frames == 95
    ref = source.reference()
    for traj in (slam.online_trajectory(), slam.final_trajectory()):
        assert len(traj) == 95
        assert _drift_from_first_pose(ref, traj).max() < 0.005
    final = slam.final_trajectory()
    assert final.meta["kind"].startswith("final")
    up = final.poses[0, :3, :3] @ slam._T_cam_from_dev[:3, :3]  # world from device
    f = np.mean([s.accel for s in list(source.imu_samples())[:200]], axis=0)
    assert np.rad2deg(np.arccos((up @ f)[2] / np.linalg.norm(f))) < 2.0  # gravity is down


def test_vo_keyframe_anchors_become_factors(room_loop_app):
    """The VO's keyframes are fused from two measurements (its ``keyframe_anchors``); the
    smoother gets both, not the chain alone."""
    _, slam, _ = room_loop_app
    factors = slam.summary()["relative_factors"]
    assert 5 <= factors["anchors"] <= factors["direct"], factors
