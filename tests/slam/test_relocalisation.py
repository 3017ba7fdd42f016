"""The long-loss bookkeeping on hand-made frame sequences: when a loss starts, which
keyframe's odometry is free, what relocalises, what the estimates say."""

from iloco.config import RelocalisationConfig
from iloco.estimates import TrackingState
from iloco.slam.relocalisation import LOST, RELOCALISING, TRACKING, Relocalisation

OK, LOST_STATE, RECOVERED = TrackingState.OK, TrackingState.LOST, TrackingState.RECOVERED


def _frames(reloc: Relocalisation, t0: float, t1: float, state, keyframe_at=()):
    said = []
    t = t0
    while t < t1 - 1e-9:
        said.append(reloc.frame(t, state, any(abs(t - k) < 1e-6 for k in keyframe_at)))
        t = round(t + 0.1, 6)
    return said


def test_a_short_loss_is_the_front_ends_to_bridge() -> None:
    reloc = Relocalisation(RelocalisationConfig(lost_after_s=1.0))
    _frames(reloc, 0.0, 5.0, OK)
    said = _frames(reloc, 5.0, 5.8, LOST_STATE)  # 0.8 s: under lost_after_s
    assert reloc.state == TRACKING and not reloc.losses and set(said) == {None}


def test_a_kidnap_frees_the_new_maps_first_keyframe_and_a_crossing_loop_relocalises() -> None:
    reloc = Relocalisation(RelocalisationConfig(lost_after_s=1.0))
    _frames(reloc, 0.0, 10.0, OK)
    said = _frames(reloc, 10.0, 13.0, LOST_STATE)
    assert reloc.state == LOST and said[-1] == TrackingState.LOST
    assert not reloc.keyframe_is_free(40)  # a keyframe while lost, the old map's: not free
    # The camera is back; the front end cannot re-track and starts a map of its own.
    assert reloc.frame(13.0, LOST_STATE, True) == TrackingState.LOST
    assert reloc.keyframe_is_free(41) and not reloc.keyframe_is_free(42)
    assert reloc.frame(13.1, OK, False) is None and reloc.state == RELOCALISING
    assert not reloc.crosses(42, 45)  # both in the new map
    assert not reloc.crosses(10, 30)  # both in the old one
    assert reloc.crosses(12, 44)
    reloc.relocalised(13.9, (12, 44), jump_m=2.6)
    assert reloc.frame(14.0, OK, False) == TrackingState.RELOCALISED
    assert reloc.frame(14.1, OK, False) is None and reloc.state == TRACKING
    (loss,) = reloc.report()["losses"]
    assert loss["lost_at"] == 9.9 and loss["first_free"] == 41 and loss["loop"] == [12, 44]
    assert loss["tracking_back_at"] == 13.1 and loss["relocalised_at"] == 13.9
    assert reloc.report()["relocalised"] == 1 and not loss["bridged"]


def test_a_blackout_the_front_end_re_tracks_is_bridged() -> None:
    reloc = Relocalisation(RelocalisationConfig(lost_after_s=1.0))
    _frames(reloc, 0.0, 10.0, OK)
    _frames(reloc, 10.0, 12.0, LOST_STATE)
    assert reloc.frame(12.0, RECOVERED, True) is None
    assert reloc.state == TRACKING and reloc.report()["losses"][0]["bridged"]
    assert not reloc.keyframe_is_free(50)


def test_relocalising_gives_up_after_a_while_and_a_new_loss_is_its_own() -> None:
    reloc = Relocalisation(RelocalisationConfig(lost_after_s=1.0, give_up_after_s=2.0))
    _frames(reloc, 0.0, 5.0, OK)
    _frames(reloc, 5.0, 7.0, LOST_STATE, keyframe_at=(6.5,))
    assert reloc.keyframe_is_free(20)
    _frames(reloc, 7.0, 9.5, OK)
    assert reloc.state == TRACKING and reloc.losses[0].gave_up_at is not None
    assert not reloc.crosses(10, 25)  # no loss is current any more
    _frames(reloc, 9.5, 11.0, LOST_STATE)
    assert len(reloc.losses) == 2 and reloc.state == LOST
