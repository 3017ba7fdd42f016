"""One session without sockets: what is recorded, decoded and dropped."""

from __future__ import annotations

import numpy as np
from phone_helpers import encode_pictures, spec_video_packet, textured

import iloco.phone.session as session_module
from iloco.phone.live import LiveSession
from iloco.phone.session import PhoneSession
from iloco.phone.wire import Framer
from iloco.recording import SessionReader
from iloco.recording import schema as s
from iloco.types import RgbdFrame

K = (1500.0, 1500.0, 959.5, 539.5)
DEPTH = np.full((180, 320), 3.0, dtype="<f2").tobytes()


def feed(session: PhoneSession, nals_per_picture, start: int = 0) -> None:
    framer = Framer("video")
    for i, nals in enumerate(nals_per_picture):
        data = b"".join(spec_video_packet(1.0 + (start + i) / 30, n, DEPTH, K) for n in nals)
        for p in framer.feed(data):
            session.video_packet(p)
        session.video_quiet()


def test_pictures_before_the_first_key_frame_are_dropped(tmp_path):
    nals = encode_pictures([textured(i) for i in range(6)], keyint=4)
    live = LiveSession("t", {}, max_frames=10)  # nobody reads here: keep every frame
    session = PhoneSession("t", "127.0.0.1", tmp_path / "session.mcap", live, min_free_bytes=0)
    feed(session, nals[1:], start=1)  # joined mid-stream: pictures 1-3 have no key frame
    session.close()
    assert session.stats.drops["before the first key frame"] == 3
    frames = [e for e in live.events() if isinstance(e, RgbdFrame)]
    assert [round((f.t - 1.0) * 30) for f in frames] == [4, 5]
    assert SessionReader(tmp_path / "session.mcap").topics()[s.TOPIC_VIDEO] == 2


def test_decoder_behind_skips_to_next_key_frame_but_records_all(tmp_path, monkeypatch):
    monkeypatch.setattr(session_module, "MAX_DECODE_BACKLOG", 0)
    nals = encode_pictures([textured(i) for i in range(6)], keyint=3)
    session = PhoneSession("t", "127.0.0.1", tmp_path / "session.mcap", None, min_free_bytes=0)
    feed(session, nals)
    session.close()
    assert session.stats.decoded == 2  # the key frames
    assert session.stats.drops["decoder behind: skipped to the next key frame"] == 4
    assert session.stats.decode_errors == 0
    reader = SessionReader(tmp_path / "session.mcap")
    assert reader.topics()[s.TOPIC_VIDEO] == 6
    assert len([e for e in reader.events() if isinstance(e, RgbdFrame)]) == 6


def test_metadata_of_a_live_recording(tmp_path):
    session = PhoneSession("t", "10.0.0.7", tmp_path / "session.mcap", None, min_free_bytes=0)
    session.close()
    meta = SessionReader(tmp_path / "session.mcap").metadata
    assert meta["source"] == "iphone-stream-v1" and meta["protocol"] == "iphone-stream-v1"
    assert meta["timing"] == "send" and meta["image_streams"] == ["colour", "depth"]
    assert meta["phone_address"] == "10.0.0.7"
