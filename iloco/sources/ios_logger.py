"""ios_logger folders (ARKit mode): raw and fused CoreMotion IMU, ARKit poses, frame intrinsics.

The app writes each sensor to its own text file with Unix-epoch stamps; some stamps go
backwards and some intervals are long. Rows are sorted by time, exact repeats dropped, and
both are counted in the metadata warnings. The raw accelerometer and gyro come at their own
stamps: raw samples are taken at the gyro's stamps with the accelerometer interpolated
linearly (they are about a millisecond apart).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import (
    R_ARKITCAM_FROM_DEV,
    R_CAM_FROM_ARKITCAM,
    R_CAM_FROM_DEV,
    STANDARD_GRAVITY,
    rotation_from_quat,
)
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    Table,
    clean_times,
    device_motion_sample,
    imu_events,
    intrinsics_dict,
    merge_by_time,
    read_table,
    video_frames,
    video_size,
)
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory

#: The picture size the intrinsics of Frames.txt are given for (the app's ARKit video format).
INTRINSICS_SIZE = (1920, 1440)
#: An interval over 1.5x the median (15 ms at 100 Hz) is a gap: a sample or more lost.
GAP_FACTOR = 1.5
IMU_CHOICES = ("raw", "fused", "both")


class IosLoggerSource:
    """An ios_logger folder; ``imu`` picks the raw sensors, CoreMotion's fused device motion,
    or both interleaved (for conversion to MCAP, which keeps them on separate topics)."""

    kind = "ios_logger"

    @staticmethod
    def looks_like(path: Path) -> bool:
        names = ("ARposes.txt", "Accel.txt", "Gyro.txt", "MotARH.txt", "Frames.txt")
        return sum((path / n).is_file() for n in names) >= 2

    def __init__(self, folder: str | Path, imu: str = "raw") -> None:
        self.folder = Path(folder)
        self.name = f"ios_logger folder {self.folder}"
        if imu not in IMU_CHOICES:
            raise SourceError(f"imu must be one of {', '.join(IMU_CHOICES)}, not {imu!r}")
        if not self.looks_like(self.folder):
            raise SourceError(
                f"{self.folder}: not an ios_logger folder (needs two of ARposes.txt, Accel.txt, "
                "Gyro.txt, MotARH.txt, Frames.txt)"
            )
        self.imu = imu
        self._warnings: list[str] = []
        self.time_issues: dict[str, dict] = {}
        accel = self._table("Accel.txt", 4, "accelerometer")
        gyro = self._table("Gyro.txt", 4, "gyro")
        self._fused = self._table("MotARH.txt", 11, "device motion")
        self._poses = self._table("ARposes.txt", 8, "pose")
        self._frames = self._table("Frames.txt", 6, "frame")

        self._raw = None
        if accel is not None and gyro is not None:
            self._raw = self._pair_raw(accel, gyro)
        if imu in ("raw", "both") and self._raw is None:
            raise SourceError(f"{self.folder}: raw IMU needs Accel.txt and Gyro.txt")
        if imu in ("fused", "both") and self._fused is None:
            raise SourceError(f"{self.folder}: fused IMU needs MotARH.txt")

        self._video = None
        for name in ("Frames.m4v", "Frames.mp4", "Frames.mov"):
            if (self.folder / name).is_file():
                self._video = self.folder / name
        self._video_size = None
        if self._video is not None:
            if self._frames is None:
                raise SourceError(f"{self._video}: video without Frames.txt (no times)")
            w, h, n = video_size(self._video)
            self._video_size = (w, h)
            if n and n != len(self._frames):
                self._warnings.append(
                    f"{self._video.name} has {n} pictures for {len(self._frames)} rows of "
                    "Frames.txt; paired by frame number"
                )
        elif self._frames is not None:
            self._warnings.append("no Frames.m4v: no images, IMU and poses only")

    def _table(self, name: str, ncols: int, label: str) -> Table | None:
        path = self.folder / name
        if not path.is_file():
            return None
        table, counts = clean_times(read_table(path, ncols), label, GAP_FACTOR)
        self._warnings += table.warnings
        self.time_issues[name] = counts
        return table

    def _pair_raw(self, accel: Table, gyro: Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ta, a = accel.values[:, 0], accel.values[:, 1:4]
        tg, g = gyro.values[:, 0], gyro.values[:, 1:4]
        inside = (tg >= ta[0]) & (tg <= ta[-1])
        if not inside.all():
            self._warnings.append(
                f"{int((~inside).sum())} gyro samples outside the accelerometer's time span dropped"
            )
        t = tg[inside]
        a_at_g = np.stack([np.interp(t, ta, a[:, k]) for k in range(3)], axis=1)
        # Raw accelerometer in g with Apple's sign (-1 g "up"): specific force is -9.80665 a.
        return t, g[inside], -STANDARD_GRAVITY * a_at_g

    @property
    def metadata(self) -> dict:
        meta = {
            "source": "ios_logger",
            "device": "iPhone/iPad (ios_logger app, ARKit mode)",
            "protocol": "ios_logger folder",
            "timing": "capture",
            "clock": "Unix epoch seconds, one clock for all files",
            "image_streams": ["colour"] if self._video is not None else [],
            "imu": self.imu,
            "imu_frame": "CoreMotion device",
            "gravity_removed": {"raw": False, "fused": True, "both": "per sample"}[self.imu],
            "accel_sign": "Accel.txt: Apple's raw accelerometer in g; specific force = -9.80665 a",
            "R_cam_from_dev": R_CAM_FROM_DEV.tolist(),
            "R_arkitcam_from_dev": R_ARKITCAM_FROM_DEV.tolist(),
            "world_frame": "arkit y-up",
            "reference_camera_axes": "OpenCV (converted from ARKit's x right, y up, z back)",
            "time_issues": self.time_issues,
            "warnings": list(self._warnings),
        }
        if self._frames is not None:
            first = self._frames.values[0]
            k = Intrinsics(first[2], first[3], first[4], first[5], *INTRINSICS_SIZE)
            meta["intrinsics"] = intrinsics_dict(k)
            meta["intrinsics_per_frame"] = True
        if self._video_size is not None:
            meta["colour_resolution"] = list(self._video_size)
        return meta

    def stream_times(self) -> dict[str, np.ndarray]:
        """Time stamps per stream, without decoding anything."""
        out = {}
        if self._raw is not None:
            out["IMU raw"] = self._raw[0]
        if self._fused is not None:
            out["IMU device motion"] = self._fused.values[:, 0]
        if self._video is not None:
            out["colour"] = self._frames.values[:, 0]
        elif self._frames is not None:
            out["frame intrinsics (no images)"] = self._frames.values[:, 0]
        if self._poses is not None:
            out["reference poses"] = self._poses.values[:, 0]
        return out

    def imu_samples(self, kind: str | None = None) -> Iterator[ImuSample]:
        """IMU samples of ``kind`` ("raw", "fused", "both"; default: the source's choice)."""
        kind = kind or self.imu
        streams = []
        if kind in ("raw", "both") and self._raw is not None:
            streams.append(imu_events(*self._raw))
        if kind in ("fused", "both") and self._fused is not None:
            streams.append(self._fused_samples())
        return merge_by_time(*streams)

    def _fused_samples(self) -> Iterator[ImuSample]:
        v = self._fused.values
        for row in v:
            yield device_motion_sample(float(row[0]), row[1:4], row[7:10], row[4:7])

    def frames(self) -> Iterator[RgbdFrame]:
        """Colour-only frames from Frames.m4v with each frame's own intrinsics."""
        if self._video is None:
            return
        rows = {int(r[1]): r for r in self._frames.values}
        w, h = self._video_size
        for number, picture in enumerate(video_frames(self._video)):
            row = rows.get(number)
            if row is None:
                continue
            k = Intrinsics(row[2], row[3], row[4], row[5], *INTRINSICS_SIZE)
            if (w, h) != INTRINSICS_SIZE:
                k = k.scaled(w, h)
            yield RgbdFrame(float(row[0]), k, picture)

    def events(self) -> Iterator[Event]:
        return merge_by_time(self.frames(), self.imu_samples())

    def reference(self) -> Trajectory | None:
        """ARKit camera poses, camera-to-world, converted to OpenCV camera axes."""
        if self._poses is None:
            return None
        v = self._poses.values  # t, x, y, z, qw, qx, qy, qz
        poses = np.tile(np.eye(4), (v.shape[0], 1, 1))
        q_xyzw = np.concatenate([v[:, 5:8], v[:, 4:5]], axis=1)
        poses[:, :3, :3] = rotation_from_quat(q_xyzw) @ R_CAM_FROM_ARKITCAM.T
        poses[:, :3, 3] = v[:, 1:4]
        return Trajectory(v[:, 0].copy(), poses, {"source": self.name, "world_frame": "arkit y-up"})
