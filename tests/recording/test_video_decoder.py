"""The recording's H.264 decoder: the same pixels as PyAV's own conversion, close to the source."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.recording.reader import _VideoDecoder
from iloco.video import H264Encoder, psnr

av = pytest.importorskip("av")


def _pictures(n: int, w: int = 160, h: int = 96) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    # Grey 8x8 blocks: texture in luma, none in the chroma that 4:2:0 halves.
    grey = rng.integers(0, 256, (h // 8 + 1, (w + n * 4) // 8 + 1), dtype=np.uint8)
    grey = np.repeat(np.repeat(grey, 8, axis=0), 8, axis=1)[:h, : w + n * 4]
    base = np.repeat(grey[:, :, None], 3, axis=2)
    return [np.ascontiguousarray(base[:, 4 * i : 4 * i + w]) for i in range(n)]


def test_decoder_matches_pyav_conversion_and_source() -> None:
    pictures = _pictures(12)
    enc = H264Encoder(160, 96, keyframe_interval=5)
    units = [enc.encode(p) for p in pictures]
    ours = _VideoDecoder()
    reference = av.CodecContext.create("h264", "r")
    reference.thread_type = "NONE"
    got, want = [], []
    for i, unit in enumerate(units):
        got += ours.decode(unit, i)
        packet = av.Packet(unit)
        packet.pts = i
        want += [(f.pts, f.to_ndarray(format="rgb24")) for f in reference.decode(packet)]
    got += ours.flush()
    assert ours.errors == 0
    assert [k for k, _ in got] == list(range(len(pictures)))
    assert [k for k, _ in got] == [k for k, _ in want]
    for (_, a), (_, b) in zip(got, want, strict=True):
        assert a.dtype == np.uint8 and a.shape == (96, 160, 3)
        assert np.array_equal(a, b)  # one converter on one thread: the same pixels
    # And the pictures are the ones encoded (crf 18: well above 30 dB).
    assert min(psnr(a, p) for (_, a), p in zip(got, pictures, strict=True)) > 30.0
