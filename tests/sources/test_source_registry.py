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
