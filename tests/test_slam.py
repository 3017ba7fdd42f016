"""The online Slam object on a simulated session with the iLoco app's stamps, and its config."""

import numpy as np
import pytest
from pydantic import ValidationError

from iloco.config import SlamConfig, dump_config, load_config
from iloco.eval import evaluate
from iloco.recording import SessionReader
from iloco.slam import Slam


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
    # Measured: 26.8 ms applied (from the first 8.3 s), 27.3 ms refined over all 10 s.
    assert abs(slam.offset_s - truth) < 0.005
    assert abs(slam.time_offset_refined.offset_s - truth) < 0.005


def test_fused_beats_vision_alone(room_loop_app):
    """Measured on this 10 s session: VO 11.4 mm, fused final 4.8 mm (0.42x), online 5.4."""
    reader, slam, _ = room_loop_app
    ref = reader.reference()
    vo = slam._front.trajectory()  # the same front end, vision only, at its send stamps
    ate_vo = evaluate(ref, vo).as_dict()["ate"]["rmse"]
    final = slam.final_trajectory()
    online = slam.online_trajectory()
    ate_final = evaluate(ref, final).as_dict()["ate"]["rmse"]
    ate_online = evaluate(ref, online).as_dict()["ate"]["rmse"]
    assert ate_final <= 0.01
    assert ate_final <= 0.6 * ate_vo
    assert ate_online <= 0.015
    assert len(final) >= 0.9 * len(vo)


def test_outputs_are_causal_estimates_on_the_imu_clock(room_loop_app):
    reader, slam, emitted = room_loop_app
    assert len(emitted) == slam.stats.frames
    phases = [e.info["phase"] for e in emitted]
    assert phases[0] == "warmup" and phases[-1] == "fused"
    online = slam.online_trajectory()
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
