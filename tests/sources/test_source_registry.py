"""open_source: each real folder is recognised by its files; unknown input fails clearly."""

import pytest

from iloco.recording import SessionReader, SessionWriter
from iloco.sources import Source, SourceError
from iloco.sources.registry import detect_kind, open_source

REAL = {
    "iphone-stray-16s": "stray",
    "iphone-arkit-imu-44s": "ios_logger",
    "iphone-3dscanner-head": "scanner3d",
    "euroc-v1_01-micro": "euroc",
    "kinect-rgbd-5": "rgbd_folder",
}


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_folders_are_detected(shared_data, name):
    assert detect_kind(shared_data(name)) == REAL[name]


def test_open_with_options_and_forced_kind(shared_data):
    src = open_source(shared_data("iphone-arkit-imu-44s"), imu="fused")
    assert isinstance(src, Source) and src.metadata["imu"] == "fused"
    src = open_source(f"ios_logger:{shared_data('iphone-arkit-imu-44s')}")
    assert src.metadata["imu"] == "raw"
    with pytest.raises(SourceError, match="bad option"):
        open_source(shared_data("iphone-stray-16s"), imu="fused")


def test_unknown_folder_lists_what_was_looked_for(tmp_path):
    (tmp_path / "notes.txt").write_text("hello\n")
    with pytest.raises(SourceError, match=r"looked for: odometry\.csv \+ depth/"):
        open_source(tmp_path)
    with pytest.raises(SourceError, match="no such file"):
        open_source(tmp_path / "missing")
    with pytest.raises(SourceError, match="unknown file kind"):
        open_source(tmp_path / "notes.txt")


def test_mcap_opens_as_session_reader(tmp_path):
    path = tmp_path / "s.mcap"
    with SessionWriter(path, {"source": "test"}) as w:
        w.write_imu(1.0, [0, 0, 0], [0, 0, 9.8])
    src = open_source(path)
    assert isinstance(src, SessionReader) and isinstance(src, Source)


def test_colour_false_drops_the_colour_of_any_source_and_is_recorded(simulated):
    """``-o colour=false``: the same depth and IMU, no colour, and the option in what a run
    records (so its config.yaml opens it the same way); a bad word is a clear error."""
    import numpy as np

    from iloco.types import ImuSample, RgbdFrame

    path = simulated("room-loop", duration=0.5)
    plain = list(open_source(path).events())
    src = open_source(path, colour="false")
    events = list(src.events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    before = [e for e in plain if isinstance(e, RgbdFrame)]
    assert len(frames) == len(before) > 10 and all(f.colour is None for f in frames)
    assert all(f.colour is not None for f in before)
    assert [e.t for e in events] == [e.t for e in plain]
    assert sum(isinstance(e, ImuSample) for e in events) > 10
    np.testing.assert_array_equal(frames[3].depth, before[3].depth)
    assert frames[0].intrinsics == before[0].depth_intrinsics  # the depth's own now
    assert src.metadata["colour_dropped"] is True
    assert src.opened_as == (str(path), {"colour": False})
    with pytest.raises(SourceError, match="colour must be true or false"):
        open_source(path, colour="maybe")
