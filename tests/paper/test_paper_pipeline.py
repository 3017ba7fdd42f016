"""``--mode paper`` end to end on a short simulated session, against its ground truth."""

import json

import numpy as np
import pytest

from iloco.config import SlamConfig
from iloco.paper import PaperSlam
from iloco.run import run_source
from iloco.sources.registry import open_source
from iloco.types import RgbdFrame


@pytest.fixture(scope="module")
def paper_run(simulated, tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    return run_source(open_source(simulated("room-loop", duration=10.0)), "paper", out), out


def test_paper_mode_follows_the_lit_room_within_its_vo_noise(paper_run) -> None:
    """The first 10 s of the room loop are lit and textured: the paper's VO tracks every
    frame and the IMU factors smooth it. Measured ATE 3.1 cm; a broken factor (a wrong
    frame, sign or unit) makes it metres, so the tolerance is 8 cm."""
    result, out = paper_run
    ate = result.evaluation.as_dict()["ate"]["rmse"]
    print(f"paper ATE {ate:.4f} m")
    assert ate < 0.08
    report = json.loads((out / "run.json").read_text())["paper"]
    assert report["imu"] is True
    assert report["frames"] == 300 and report["vo_failed"] <= 3
    # Raw IMU: gravity from the still start, along the scene's down in the first camera.
    assert np.linalg.norm(report["gravity_world"]) == pytest.approx(9.81, abs=0.1)


def test_without_imu_it_is_its_vo_alone(simulated_frames) -> None:
    """A source without IMU: every frame's pose chains the VO's motions (one factor each)."""
    frames, reference = simulated_frames("room-loop", duration=10.0)
    slam = PaperSlam(SlamConfig())
    for frame in frames[:150]:
        slam.process(frame)
    slam.finish()
    trajectory = slam.trajectory()
    assert len(trajectory.timestamps) == 150 and slam.report()["paper"]["imu"] is False
    truth = reference.poses[np.searchsorted(reference.timestamps, trajectory.timestamps[-1])]
    first = reference.poses[np.searchsorted(reference.timestamps, trajectory.timestamps[0])]
    end = np.linalg.inv(first) @ truth
    # 5 s, 0.85 m walked: its frame-to-frame VO random-walks about 1.4 cm a frame (the depth
    # noise of one 3D-3D fit), measured 21 cm at the end; the motions chained inverted would
    # end 1.7 m off.
    assert np.linalg.norm(trajectory.poses[-1][:3, 3] - end[:3, 3]) < 0.4


def test_a_source_without_colour_is_refused_clearly_and_colourless_frames_are_skipped(
    simulated_frames,
) -> None:
    from iloco.sim.render import default_intrinsics

    with pytest.raises(ValueError, match="needs colour and depth; this source has depth"):
        PaperSlam(SlamConfig(), metadata={"image_streams": ["depth", "confidence"]})
    frames, _ = simulated_frames("room-loop", duration=10.0)
    slam = PaperSlam(SlamConfig(), metadata={"image_streams": ["colour", "depth"]})
    depth_only = RgbdFrame(0.01, default_intrinsics(), depth=np.ones((360, 640), np.float32))
    assert slam.process(frames[0]) is not None and slam.process(depth_only) is None
    assert slam.report()["paper"]["frames_skipped"] == 1 and len(slam._times) == 1
