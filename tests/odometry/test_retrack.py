"""Re-tracking: a frame vision cannot track against its keyframe is tracked against the
previous frame (or a recent keyframe) before it is declared lost, and becomes a keyframe."""

from dataclasses import replace

import numpy as np
import pytest
from wall_views import K, wall_view

from iloco.odometry import TrackingState
from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig
from iloco.types import RgbdFrame


@pytest.mark.parametrize("retrack", [False, True])
def test_a_frame_beyond_the_keyframe_is_tracked_against_the_previous_frame(retrack):
    """Steps of 1.2 m along the wall (300 px): frame 1 overlaps the keyframe by half and is
    tracked (motion-triggered keyframes are off, so it stays a plain frame); frame 2 shares
    only 40 px with the keyframe (no pose hypothesis) but half its view with frame 1."""
    config = replace(
        RgbdVoConfig(),
        max_speed=None,
        max_angular_rate=None,
        keyframe_translation=100.0,
        retrack=retrack,
    )
    vo = RgbdOdometry(config, fallback=None)
    estimates = []
    for i, tx in enumerate([0.0, 1.2, 2.4]):
        rgb, depth = wall_view(tx)
        estimates.append(vo.process(RgbdFrame(i / 30, K, rgb, depth)))
    assert estimates[1].state is TrackingState.OK and not estimates[1].keyframe
    last = estimates[2]
    if not retrack:
        assert last.state is TrackingState.LOST
        return
    assert last.state is TrackingState.OK
    assert last.info["retracked"] == "previous frame"
    assert last.ref_t == estimates[1].t  # the measured motion is from frame 1
    assert last.keyframe  # later frames match this newest view
    assert abs(last.T_world_from_cam[0, 3] - 2.4) < 0.02
    assert np.allclose(last.T_world_from_cam[1:3, 3], 0.0, atol=0.02)
    assert np.allclose(last.T_ref_from_cam[:3, 3], [1.2, 0.0, 0.0], atol=0.02)


@pytest.mark.parametrize("backoff", [0, 3])
def test_failed_retracks_in_a_row_back_off_until_vision_tracks_again(backoff):
    """A plain wall fails every re-track: after ``retrack_backoff`` failures in a row only
    every ``retrack_backoff``-th frame tries its references; vision tracking again (or a
    re-track that finds one) ends the backoff at once."""
    from iloco.odometry.rgbd_recovery import Retracker

    tried: list[int] = []
    retracker = Retracker(replace(RgbdVoConfig(), retrack_backoff=backoff))
    frame = 0
    retracker.references = lambda kf: tried.append(frame) or []  # every reference fails

    def fail(n: int) -> None:
        nonlocal frame
        for _ in range(n):
            assert retracker.retrack(None, None, np.eye(4), False, 10.0, {}, None) is None
            frame += 1

    fail(12)
    if backoff == 0:
        assert tried == list(range(12))
        return
    # Three failures, then every third frame: 5, 8, 11.
    assert tried == [0, 1, 2, 5, 8, 11]
    retracker.vision_tracked()
    tried.clear()
    fail(4)
    assert tried == [12, 13, 14]  # at once again, then backing off
