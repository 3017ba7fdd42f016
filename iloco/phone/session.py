"""One phone session without the sockets: packets in; recording, live events and stats out.

The server hands every framed packet of both streams here, on its event loop. Video packets
become pictures (:mod:`iloco.phone.access_units`); each picture is recorded byte for byte with
the depth and intrinsics of its first slice's packet, and decoded off the loop
(:mod:`iloco.phone.decoder`) into an ``RgbdFrame`` for the live source. IMU packets become
gravity-removed ``ImuSample`` s (``a = -9.80665 * userAcceleration``); the app's repeated
samples are dropped. Nothing here raises on bad input: it is counted and logged.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from iloco.geometry import STANDARD_GRAVITY
from iloco.phone.access_units import AccessUnit, AccessUnitAssembler, Assembled
from iloco.phone.bitstream import BitstreamError, sps_picture_size
from iloco.phone.calibration import CalibrationError, depth_shape, picture_intrinsics
from iloco.phone.decoder import BackgroundDecoder
from iloco.phone.live import LiveSession
from iloco.phone.recorder import DEFAULT_MIN_FREE_BYTES, Recorder
from iloco.phone.stats import SessionStats
from iloco.phone.wire import ImuPacket, VideoPacket
from iloco.types import ImuSample, Intrinsics, RgbdFrame, clean_depth

log = logging.getLogger("iloco.phone")

PROTOCOL = "iphone-stream-v1"
#: Pictures waiting for the decoder before it is "behind" and skips to the next key frame.
MAX_DECODE_BACKLOG = 30
#: Largest timestamp accepted (s); MCAP stores unsigned 64-bit nanoseconds.
MAX_TIMESTAMP = 1e10


def session_metadata(phone_address: str) -> dict:
    """What a live session's recording and source say about themselves."""
    return {
        "source": PROTOCOL,
        "protocol": PROTOCOL,
        "device": "iPhone (iLoco app)",
        "phone_address": phone_address,
        "timing": "send",
        "image_streams": ["colour", "depth"],
        "gravity_removed": True,
        "world_frame": "first camera (gravity not observable from userAcceleration)",
    }


def _valid_time(t: float) -> bool:
    return math.isfinite(t) and 0.0 <= t <= MAX_TIMESTAMP


class PhoneSession:
    """The state of one session: assembler, decoder, recorder, live source, counters."""

    def __init__(
        self,
        name: str,
        phone_address: str,
        recording: Path | None,
        live: LiveSession | None = None,
        min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
    ) -> None:
        self.name = name
        self.phone_address = phone_address
        self.metadata = session_metadata(phone_address)
        self.stats = SessionStats()
        self.live = live
        self.recorder = (
            Recorder(recording, self.metadata, min_free_bytes) if recording is not None else None
        )
        self._assembler = AccessUnitAssembler()
        self._decoder = BackgroundDecoder()
        self._prepared: dict[int, tuple[np.ndarray | None, Intrinsics | None]] = {}
        self._picture_size: tuple[int, int] | None = None
        self._have_keyframe = False
        self._backlog = 0
        self._skip_to_keyframe = False
        self._lock = threading.Lock()
        self._intrinsics: Intrinsics | None = None
        self._last_imu_payload: bytes | None = None
        self._warned: set[str] = set()
        self.closed = False

    # --- video ----------------------------------------------------------------------------

    @property
    def video_waiting(self) -> bool:
        """A picture has slices but is not out yet: the server arms its quiet-time timer."""
        return self._assembler.waiting

    def video_packet(self, packet: VideoPacket) -> None:
        self.stats.video_packets += 1
        self.stats.video_bytes += len(packet.nal) + len(packet.depth)
        self.stats.video_rate.tick()
        if not _valid_time(packet.t):
            self.stats.drop("video timestamp not usable")
            return
        bad = self._assembler.bad_nal_units
        self._handle(self._assembler.push(packet))
        if self._assembler.bad_nal_units != bad:
            self.stats.drop("malformed NAL unit")
            self._warn_once(
                "nal", f"{self.name}: malformed NAL unit ({self._assembler.last_error})"
            )

    def video_quiet(self) -> None:
        """The quiet time after the last slice has passed: the open picture is complete."""
        self._handle(self._assembler.quiet())

    def video_ended(self) -> None:
        """The video connection closed: the open picture is complete."""
        self._handle(self._assembler.flush())

    def _handle(self, out: Assembled) -> None:
        for au in out.ready:
            self._ready(au)
        for au in out.done:
            self._done(au)
        self.stats.late_slices = self._assembler.late_slices

    def _ready(self, au: AccessUnit) -> None:
        self.stats.pictures += 1
        sps = au.sps
        if sps is not None:
            try:
                self._picture_size = sps_picture_size(sps)
            except BitstreamError as err:
                self._warn_once("sps", f"{self.name}: unreadable SPS ({err})")
        if not self._have_keyframe:
            if not (au.keyframe and self._picture_size is not None):
                self.stats.drop("before the first key frame")
                return
            self._have_keyframe = True
        if self._picture_size is None:
            self.stats.drop("before the first key frame")
            return
        width, height = self._picture_size
        packet = au.first_slice
        assert packet is not None
        depth16 = None
        if packet.depth:
            try:
                h, w = depth_shape(len(packet.depth), width, height)
                depth16 = np.frombuffer(packet.depth, dtype="<f2").reshape(h, w).astype(np.float16)
            except CalibrationError as err:
                self.stats.drop("depth size fits no shape")
                self._warn_once("depth", f"{self.name}: {err}; depth dropped")
        try:
            k, warning = picture_intrinsics(packet.intrinsics, width, height)
            self._intrinsics = k
            if warning:
                self._warn_once("intrinsics", f"{self.name}: {warning}")
        except (CalibrationError, ValueError) as err:
            self.stats.drop("intrinsics unusable")
            self._warn_once("intrinsics-bad", f"{self.name}: {err}; using the last good ones")
        k = self._intrinsics
        self._prepared[id(au)] = (depth16, k)  # recorded whether or not it is decoded
        with self._lock:
            if self._backlog >= MAX_DECODE_BACKLOG and not au.keyframe:
                self._skip_to_keyframe = True
            elif au.keyframe:
                self._skip_to_keyframe = False
            if self._skip_to_keyframe:
                self.stats.drop("decoder behind: skipped to the next key frame")
                return
            self._backlog += 1
        ready_at = time.perf_counter()
        future = self._decoder.submit(au.data)
        future.add_done_callback(lambda f: self._decoded(f, packet.t, depth16, k, ready_at))

    def _done(self, au: AccessUnit) -> None:
        prepared = self._prepared.pop(id(au), None)
        if prepared is None or self.recorder is None:
            return
        depth16, k = prepared
        self.recorder.picture(au.t, au.data, depth16, k)

    def _decoded(
        self,
        future: Future,
        t: float,
        depth16: np.ndarray | None,
        k: Intrinsics | None,
        ready_at: float,
    ) -> None:
        """Runs on the decoder thread when a picture is out."""
        with self._lock:
            self._backlog -= 1
        pictures = future.result()
        self.stats.decode_errors = self._decoder.decoder.errors
        if not pictures:
            self.stats.drop("undecodable picture")
            return
        rgb = pictures[-1]
        self.stats.decoded += 1
        self.stats.picture_rate.tick()
        self.stats.decode_latency(time.perf_counter() - ready_at)
        if self.live is None:
            return
        if k is None:
            self.stats.drop("picture without intrinsics")
            return
        h, w = rgb.shape[:2]
        if (k.width, k.height) != (w, h):
            k = k.scaled(w, h)
        depth = clean_depth(depth16) if depth16 is not None else None
        try:
            self.live.put("video", RgbdFrame(t, k, rgb, depth))
        except ValueError as err:
            self.stats.drop("frame not valid")
            self._warn_once("frame", f"{self.name}: {err}")

    # --- IMU ------------------------------------------------------------------------------

    def imu_packet(self, packet: ImuPacket) -> None:
        self.stats.imu_packets += 1
        self.stats.imu_rate.tick()
        if not _valid_time(packet.t):
            self.stats.drop("IMU timestamp not usable")
            return
        if packet.payload == self._last_imu_payload:
            self.stats.drop("repeated IMU sample")
            return
        self._last_imu_payload = packet.payload
        ua = np.array(packet.user_acceleration_g, dtype=float)
        gyro = np.array(packet.rotation_rate, dtype=float)
        if not (np.all(np.isfinite(ua)) and np.all(np.isfinite(gyro))):
            self.stats.drop("non-finite IMU sample")
            return
        self.stats.imu_samples += 1
        if self.recorder is not None:
            self.recorder.device_motion(packet.t, packet.rotation_rate, packet.user_acceleration_g)
        if self.live is not None:
            self.live.put("imu", ImuSample(packet.t, gyro, -STANDARD_GRAVITY * ua, True))

    # --- lifetime -------------------------------------------------------------------------

    def _warn_once(self, key: str, message: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(message)

    def close(self) -> None:
        """End of session: last picture out, decoder drained, recording closed, source ended.

        Blocks for the decoder and the recorder: call it off the event loop.
        """
        if self.closed:
            return
        self.closed = True
        self.video_ended()
        self._decoder.close(wait=True)
        if self.recorder is not None:
            self.recorder.close()
        if self.live is not None:
            self.live.finish()
            if self.live.dropped_late:
                self.stats.drops["live: out of order"] = self.live.dropped_late
            if self.live.dropped_full:
                self.stats.drops["live: consumer too slow"] = self.live.dropped_full
