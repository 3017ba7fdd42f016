"""The IMU sign on real CoreMotion data (shared/data): a = -9.80665 * userAcceleration.

ios_logger's MotARH.txt holds exactly what the iLoco app streams (rotationRate, userAccel in
g) plus gravity; Accel.txt the raw accelerometer. Streamed through the server's session, the
kinematic acceleration minus gravity must be the specific force ``-9.80665 * raw``.
"""

from __future__ import annotations

import numpy as np

from iloco.geometry import STANDARD_GRAVITY
from iloco.phone.live import LiveSession
from iloco.phone.session import PhoneSession
from iloco.phone.wire import Framer, encode_imu_packet


def test_user_acceleration_sign_on_real_recording(shared_data):
    folder = shared_data("iphone-arkit-imu-44s")
    mot = np.loadtxt(folder / "MotARH.txt", delimiter=",")
    raw = np.loadtxt(folder / "Accel.txt", delimiter=",")
    t0 = mot[0, 0]
    stream = b"".join(
        encode_imu_packet(r[0] - t0 + 1.0, tuple(r[7:10]), tuple(r[1:4])) for r in mot
    )
    live = LiveSession("real", {}, window=0.0, maxsize=10_000)
    session = PhoneSession("real", "127.0.0.1", None, live)
    framer = Framer("imu")
    for k in range(0, len(stream), 4096):  # arbitrary read boundaries
        for p in framer.feed(stream[k : k + 4096]):
            session.imu_packet(p)
    session.close()
    samples = list(live.events())
    assert len(samples) >= 0.95 * len(mot)  # only the app's repeated samples are dropped
    t = np.array([s.t for s in samples]) + t0 - 1.0
    a = np.array([s.accel for s in samples])
    assert all(s.gravity_removed for s in samples)
    keep = np.searchsorted(mot[:, 0], t)
    gravity_g = mot[np.clip(keep, 0, len(mot) - 1), 4:7]
    f_from_stream = a - STANDARD_GRAVITY * gravity_g  # raw = gravity + userAcceleration (g)
    f_raw = -STANDARD_GRAVITY * np.stack(
        [np.interp(t, raw[:, 0], raw[:, i]) for i in (1, 2, 3)], axis=1
    )
    err = np.linalg.norm(f_from_stream - f_raw, axis=1)
    assert np.median(err) < 0.1  # m/s^2 (~0.01 g)
    wrong_sign = np.linalg.norm(-a - STANDARD_GRAVITY * gravity_g - f_raw, axis=1)
    assert np.median(wrong_sign) > 2 * np.median(err)
