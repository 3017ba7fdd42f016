"""Pictures (access units) from the app's one-NAL-unit-per-packet stream, with no delay.

A bitstream parser releases a picture only when the next one begins, one frame (33 ms) late,
and the depth of the packet that released it belongs to the next picture. Here a picture
starts at a slice with ``first_mb_in_slice == 0`` or at a non-VCL NAL unit (SPS, PPS, SEI,
AUD, ...), and it is handed out twice:

* **ready** (for decoding) as soon as it is complete: when the next picture starts, or when
  the stream has been quiet for a moment after its last slice (the app sends one picture's
  NAL units back to back, tens of ms before the next picture's) — the caller's timer calls
  :meth:`AccessUnitAssembler.quiet`;
* **done** (for recording) when the next picture starts or the stream ends, so that the
  recording holds every NAL unit byte for byte even if a slice came after the quiet time.

Each picture carries the time, depth and intrinsics of its own first slice's packet.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from iloco.phone.bitstream import (
    NAL_IDR,
    NAL_SPS,
    VCL_TYPES,
    BitstreamError,
    first_mb_in_slice,
    nal_unit_type,
)
from iloco.phone.wire import VideoPacket


@dataclass(eq=False)
class AccessUnit:
    """One coded picture: its NAL units (Annex B, as received) and its first slice's packet."""

    nal_units: list[bytes] = field(default_factory=list)
    nal_types: list[int] = field(default_factory=list)
    first_slice: VideoPacket | None = None
    released: bool = False
    late_slices: int = 0

    @property
    def data(self) -> bytes:
        return b"".join(self.nal_units)

    @property
    def has_slice(self) -> bool:
        return self.first_slice is not None

    @property
    def keyframe(self) -> bool:
        return NAL_IDR in self.nal_types

    @property
    def sps(self) -> bytes | None:
        for nal, kind in zip(self.nal_units, self.nal_types, strict=True):
            if kind == NAL_SPS:
                return nal
        return None

    @property
    def t(self) -> float:
        if self.first_slice is None:
            raise ValueError("access unit has no slice")
        return self.first_slice.t


@dataclass
class Assembled:
    """What one call produced: pictures to decode now, and pictures that are final."""

    ready: list[AccessUnit] = field(default_factory=list)
    done: list[AccessUnit] = field(default_factory=list)

    def extend(self, other: Assembled) -> None:
        self.ready += other.ready
        self.done += other.done


class AccessUnitAssembler:
    """Video packets in, access units out (see the module docstring for when)."""

    def __init__(self) -> None:
        self._current = AccessUnit()
        self.bad_nal_units = 0
        self.late_slices = 0
        self.last_error = ""

    @property
    def waiting(self) -> bool:
        """True when a picture has slices but has not been released for decoding yet."""
        return self._current.has_slice and not self._current.released

    def push(self, packet: VideoPacket) -> Assembled:
        out = Assembled()
        try:
            kind = nal_unit_type(packet.nal)
            starts_picture = kind not in VCL_TYPES or first_mb_in_slice(packet.nal) == 0
        except BitstreamError as err:
            self.bad_nal_units += 1
            self.last_error = str(err)
            return out
        cur = self._current
        if starts_picture and cur.has_slice:
            out.extend(self._close())
            cur = self._current
        cur.nal_units.append(packet.nal)
        cur.nal_types.append(kind)
        if kind in VCL_TYPES:
            if cur.first_slice is None:
                cur.first_slice = packet
            elif cur.released:
                cur.late_slices += 1
                self.late_slices += 1
        return out

    def quiet(self) -> Assembled:
        """The stream has been quiet since the last NAL unit: the open picture is complete."""
        out = Assembled()
        cur = self._current
        if cur.has_slice and not cur.released:
            cur.released = True
            out.ready.append(cur)
        return out

    def flush(self) -> Assembled:
        """The stream ended: hand out the open picture (NAL units without a slice are lost)."""
        if self._current.has_slice:
            return self._close()
        self._current = AccessUnit()
        return Assembled()

    def _close(self) -> Assembled:
        out = self.quiet()
        out.done.append(self._current)
        self._current = AccessUnit()
        return out
