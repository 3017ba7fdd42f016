"""Recording stops cleanly when the disk runs low, and serving goes on."""

from __future__ import annotations

import numpy as np
from phone_helpers import (
    connect,
    encode_pictures,
    spec_video_packet,
    textured,
)
from phone_helpers import make_server as _make_server

from iloco.phone.recorder import Recorder
from iloco.recording import SessionReader
from iloco.recording import schema as s
from iloco.types import RgbdFrame

make_server = _make_server  # the fixture (see phone_helpers)


def test_low_disk_stops_recording_and_the_file_stays_readable(tmp_path, caplog):
    free = [10_000]
    rec = Recorder(
        tmp_path / "s" / "session.mcap",
        {"source": "test"},
        min_free_bytes=5_000,
        disk_free=lambda _: free[0],
        check_interval=0.0,
    )
    for k in range(5):
        rec.device_motion(1.0 + k * 0.01, (0, 0, k), (k, 0, 0))
    rec._pool.submit(lambda: free.__setitem__(0, 100)).result()  # the disk fills up
    for k in range(5, 10):
        rec.device_motion(1.0 + k * 0.01, (0, 0, k), (k, 0, 0))
    rec.close()
    assert rec.stopped and "below" in rec.stopped
    assert "recording to" in caplog.text
    reader = SessionReader(rec.path)
    assert reader.topics() == {s.TOPIC_DEVICE_MOTION: 5}
    assert reader.metadata["source"] == "test"


def test_server_serves_without_disk_space(make_server):
    # Room for every picture in the live queue: with the default (the freshest one waiting), a
    # collector thread that a loaded machine schedules late loses one, by design.
    st, live = make_server(min_free_bytes=1 << 62, live_max_frames=8)
    nals = encode_pictures([textured(i) for i in range(3)])
    depth = np.full((180, 320), 2.0, dtype="<f2").tobytes()
    with connect(st.server.video_port) as sock:
        for i, p in enumerate(nals):
            for n in p:
                sock.sendall(spec_video_packet(1.0 + i / 30, n, depth, (1500, 1500, 960, 540)))
    [record] = st.wait_finished(1)
    live.join()
    assert record.recording_stopped and "free disk space" in record.recording_stopped
    assert not record.path.exists()
    assert len([e for e in live.sessions[0] if isinstance(e, RgbdFrame)]) == 3
