"""H.264 as the iLoco app sends it: Baseline, Annex B, SPS/PPS before every key frame.

The simulator and the phone emulator encode with PyAV's libx264; recordings keep each
picture's NAL units byte for byte and decode them with PyAV.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np

NAL_SLICE = 1
NAL_IDR = 5
NAL_SEI = 6
NAL_SPS = 7
NAL_PPS = 8


def split_nal_units(stream: bytes) -> list[bytes]:
    """The NAL units of an Annex-B byte stream, each with its 4-byte start code."""
    units = []
    starts = []
    i = stream.find(b"\x00\x00\x01")
    while i != -1:
        starts.append(i)
        i = stream.find(b"\x00\x00\x01", i + 3)
    for n, pos in enumerate(starts):
        end = starts[n + 1] if n + 1 < len(starts) else len(stream)
        # A 4-byte start code's leading zero belongs to this unit, not the previous one.
        if n + 1 < len(starts) and end > 0 and stream[end - 1] == 0:
            end -= 1
        payload = stream[pos + 3 : end]
        if payload:
            units.append(b"\x00\x00\x00\x01" + payload)
    return units


def nal_type(unit: bytes) -> int:
    """The nal_unit_type of a NAL unit that starts with a start code."""
    offset = 4 if unit.startswith(b"\x00\x00\x00\x01") else 3
    return unit[offset] & 0x1F


class H264Encoder:
    """RGB pictures in, one Annex-B access unit (bytes) per picture out, with no delay."""

    def __init__(
        self, width: int, height: int, fps: float = 30.0, keyframe_interval: int = 30, crf: int = 18
    ) -> None:
        import av

        if width % 2 or height % 2:
            raise ValueError(f"H.264 4:2:0 needs an even picture size, got {width}x{height}")
        self._av = av
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height = width, height
        ctx.pix_fmt = "yuv420p"
        ctx.time_base = Fraction(1, 1000)
        ctx.framerate = Fraction(fps).limit_denominator(1000)
        ctx.gop_size = keyframe_interval
        ctx.max_b_frames = 0
        ctx.options = {
            "profile": "baseline",
            "preset": "veryfast",
            "tune": "zerolatency",
            "crf": str(crf),
            "x264-params": f"keyint={keyframe_interval}:min-keyint={keyframe_interval}"
            ":scenecut=0:repeat-headers=1:threads=1",
        }
        self._ctx = ctx
        self._count = 0

    def encode(self, rgb: np.ndarray) -> bytes:
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self._count
        self._count += 1
        packets = self._ctx.encode(frame)
        return b"".join(bytes(p) for p in packets)

    def close(self) -> bytes:
        return b"".join(bytes(p) for p in self._ctx.encode(None))


def psnr(image: np.ndarray, reference: np.ndarray) -> float:
    """Peak signal-to-noise ratio (dB) of an 8-bit picture against its reference."""
    if image.shape != reference.shape:
        raise ValueError(f"pictures differ in shape: {image.shape} vs {reference.shape}")
    mse = float(np.mean((image.astype(np.float64) - reference.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)
