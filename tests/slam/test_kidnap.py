"""Global relocalisation wired through the Slam: a kidnapped phone (camera covered, IMU off,
carried back 2.6 m and turned 92 deg to where it was 7.5 s before) finds the map again, and
its poses after the kidnap are in the frame of those before it."""

from __future__ import annotations

import pytest

from iloco.estimates import TrackingState
from iloco.eval.recovery import error_after_gap
from iloco.recording import SessionReader
from iloco.slam import Slam

#: At CI's size and rate (the 60 s sessions at full size are in bench/bench_relocalisation.py).
SESSION = dict(
    duration=18.0, timing="app", lap_time=0.0, fps=15.0, colour_size=(480, 270),
    depth_size=(240, 135), kidnaps=((12.0, 2.0),),
)  # fmt: skip
BACK = 100.0 + 14.0  # the camera's return on the session clock (SimOptions.clock_origin)


@pytest.fixture(scope="module")
def kidnapped(simulated):
    source = SessionReader(simulated("room-loop", **SESSION))
    slam = Slam(metadata=source.metadata)
    states = []
    for event in source.events():
        est = slam.process(event)
        if est is not None and est.info.get("phase") != "imu":
            states.append((est.t, est.state))
    slam.finish()
    yield source, slam, states
    slam.close()


def test_a_kidnapped_phone_relocalises_within_2_s_into_the_maps_frame(kidnapped) -> None:
    source, slam, states = kidnapped
    kidnap = source.metadata["kidnaps"][0]
    assert kidnap["moved_m"] > 2.0 and kidnap["turned_deg"] > 90.0
    report = slam.summary()["relocalisation"]
    (loss,) = report["losses"]
    assert not loss["bridged"] and loss["first_free"] is not None
    # The 2 s holds at full size and 30 fps (bench/bench_relocalisation.py); here, at
    # 15 fps, keyframes come half as often, and the loop closer's two detections and the
    # worker's two-keyframe delay take longer (2.0 s measured).
    assert loss["relocalised_at"] - BACK < 2.5, loss
    match, query = loss["loop"]
    assert match < loss["first_free"] <= query
    assert loss["jump_m"] > 1.0  # the online pose was moved into the map: a jump
    # Error after it, in the frame of the poses before it (not a new alignment).
    gap_start = BACK - 2.0
    final = error_after_gap(source.reference(), slam.final_trajectory(), gap_start, BACK, 0.02)
    online = error_after_gap(
        source.reference(), slam.online_trajectory(), gap_start, loss["relocalised_at"], 0.02
    )
    assert final.ate_m < 0.05 and online.ate_m < 0.05, (final, online)
    # The estimates said so: lost over the kidnap, relocalised once, then tracking.
    said = [s for t, s in states if t > gap_start + 1.5]
    assert TrackingState.LOST in said
    assert said.count(TrackingState.RELOCALISED) == 1
    assert said[-1] == TrackingState.OK
