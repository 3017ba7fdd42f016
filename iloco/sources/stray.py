"""Stray Scanner folders (LiDAR iPhone app): depth, confidence, IMU, ARKit poses, colour video.

The depth PNGs carry no time: a frame's time is its ``odometry.csv`` row's, so frames the
odometry does not cover are dropped and reported. ``imu.csv`` holds the raw accelerometer with
Apple's sign (about -9.81 along "up"), in m/s^2 or g depending on the app's version: the unit
is detected from the magnitude while the phone is quiet, and specific force is ``-a``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import R_CAM_FROM_DEV, STANDARD_GRAVITY, rotation_from_quat
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    depth_frame_mm,
    image_size,
    imu_events,
    intrinsics_dict,
    merge_by_time,
    read_depth_mm,
    read_image,
    read_table,
    video_frames,
    video_size,
)
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory

#: The colour resolution camera_matrix.csv is given for when there is no rgb.mp4 to ask.
DEFAULT_COLOUR_SIZE = (1920, 1440)


def detect_accel_scale(accel: np.ndarray, gyro: np.ndarray, path: Path) -> tuple[float, str]:
    """Scale from the file's unit to m/s^2: the median magnitude over the quietest quarter of
    samples (by gyro rate) is ~1 for g and ~9.8 for m/s^2."""
    if accel.shape[0] == 0:
        raise SourceError(f"{path}: no IMU rows")
    quiet = np.argsort(np.linalg.norm(gyro, axis=1))[: max(1, accel.shape[0] // 4)]
    magnitude = float(np.median(np.linalg.norm(accel[quiet], axis=1)))
    if 0.5 < magnitude < 2.0:
        return STANDARD_GRAVITY, "g"
    if 5.0 < magnitude < 20.0:
        return 1.0, "m/s^2"
    raise SourceError(
        f"{path}: acceleration magnitude at rest is {magnitude:.3g}, neither ~1 g nor ~9.8 m/s^2"
    )


class StraySource:
    """A Stray Scanner export folder as a :class:`~iloco.sources.Source`."""

    kind = "stray"

    @staticmethod
    def looks_like(path: Path) -> bool:
        return (path / "odometry.csv").is_file() and (path / "depth").is_dir()

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.name = f"Stray Scanner folder {self.folder}"
        if not self.looks_like(self.folder):
            raise SourceError(
                f"{self.folder}: not a Stray Scanner folder (needs odometry.csv, depth/)"
            )
        warnings: list[str] = []

        K = read_table(self.folder / "camera_matrix.csv", 3).values
        if K.shape != (3, 3):
            raise SourceError(f"{self.folder / 'camera_matrix.csv'}: expected 3 rows of 3 numbers")
        self._video = self.folder / "rgb.mp4"
        if self._video.is_file():
            w, h, n_video = video_size(self._video)
        else:
            self._video = None
            w, h = DEFAULT_COLOUR_SIZE
            n_video = 0
        self.colour_intrinsics = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)

        odo = read_table(self.folder / "odometry.csv", 9)
        warnings += odo.warnings
        self._odometry = odo.values
        frame_ids = odo.values[:, 1].astype(int)
        if np.any(np.diff(odo.values[:, 0]) <= 0):
            raise SourceError(f"{odo.path}: time stamps are not increasing")

        depth_files = {int(p.stem): p for p in (self.folder / "depth").glob("*.png")}
        if not depth_files:
            raise SourceError(f"{self.folder / 'depth'}: no depth PNGs")
        timed = set(frame_ids.tolist())
        untimed = sorted(set(depth_files) - timed)
        if untimed:
            warnings.append(
                f"{len(untimed)} depth frames without an odometry time "
                f"({untimed[0]:06d}-{untimed[-1]:06d}) dropped"
            )
        missing = sorted(timed - set(depth_files))
        if missing:
            warnings.append(f"{len(missing)} odometry rows without a depth PNG dropped")
        self._frames = [
            (float(t), int(i))
            for t, i in zip(odo.values[:, 0], frame_ids, strict=True)
            if int(i) in depth_files
        ]
        self._depth_files = depth_files
        self._has_confidence = (self.folder / "confidence").is_dir()
        dw, dh = image_size(depth_files[self._frames[0][1]])
        self.depth_intrinsics = self.colour_intrinsics.scaled(dw, dh)
        if self._video is not None and n_video and n_video != len(depth_files):
            warnings.append(
                f"rgb.mp4 has {n_video} pictures for {len(depth_files)} depth frames; "
                "pictures are paired with depth frames by index"
            )

        imu = read_table(self.folder / "imu.csv", 7)
        warnings += imu.warnings
        values = imu.values[np.argsort(imu.values[:, 0], kind="stable")]
        if np.any(np.diff(imu.values[:, 0]) < 0):
            warnings.append("imu.csv: time stamps go backwards; sorted")
        scale, unit = detect_accel_scale(values[:, 1:4], values[:, 4:7], imu.path)
        self._imu_t = values[:, 0].copy()
        self._imu_gyro = values[:, 4:7].copy()
        # Apple's raw accelerometer reads -g "up": the specific force is its negative.
        self._imu_accel = -scale * values[:, 1:4]
        self._accel_unit = unit
        self._warnings = warnings

    @property
    def metadata(self) -> dict:
        streams = (["colour"] if self._video is not None else []) + ["depth"]
        if self._has_confidence:
            streams.append("confidence")
        return {
            "source": "stray_scanner",
            "device": "LiDAR iPhone (Stray Scanner app)",
            "protocol": "stray scanner folder",
            "timing": "capture",
            "clock": "seconds since boot, one clock for all files",
            "image_streams": streams,
            "intrinsics": intrinsics_dict(self.colour_intrinsics),
            "depth_intrinsics": intrinsics_dict(self.depth_intrinsics),
            "colour_resolution": [self.colour_intrinsics.width, self.colour_intrinsics.height]
            if self._video is not None
            else None,
            "depth_resolution": [self.depth_intrinsics.width, self.depth_intrinsics.height],
            "depth_units": "uint16 mm",
            "imu": "raw",
            "imu_frame": "CoreMotion device",
            "accel_unit_in_file": self._accel_unit,
            "accel_sign": "Apple raw accelerometer (reads -g up); specific force = -a",
            "gravity_removed": False,
            "R_cam_from_dev": R_CAM_FROM_DEV.tolist(),
            "world_frame": "arkit y-up",
            "untimed_frames": "dropped",
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        """Time stamps per stream, without reading any image."""
        frame_t = np.array([t for t, _ in self._frames])
        out = {"depth": frame_t}
        if self._video is not None:
            out["colour"] = frame_t
        if self._has_confidence:
            out["confidence"] = frame_t
        out["IMU raw"] = self._imu_t
        out["reference poses"] = self._odometry[:, 0]
        return out

    def frames(self) -> Iterator[RgbdFrame]:
        """Depth (and confidence, colour) frames, read one at a time."""
        pictures = video_frames(self._video) if self._video is not None else None
        next_picture = 0
        for t, index in self._frames:
            colour = None
            if pictures is not None:
                while next_picture <= index:
                    colour = next(pictures, None)
                    next_picture += 1
                    if colour is None:
                        pictures = None
                        break
            depth_mm = read_depth_mm(self._depth_files[index])
            confidence = None
            conf_path = self.folder / "confidence" / f"{index:06d}.png"
            if self._has_confidence and conf_path.is_file():
                confidence = read_image(conf_path)
                if confidence.shape != depth_mm.shape:
                    raise SourceError(f"{conf_path}: shape {confidence.shape} is not the depth's")
            if colour is not None:
                h, w = colour.shape[:2]
                k = self.colour_intrinsics
                if (w, h) != (k.width, k.height):
                    k = k.scaled(w, h)
                yield depth_frame_mm(t, k, depth_mm, colour, confidence)
            else:
                yield depth_frame_mm(t, self.depth_intrinsics, depth_mm, None, confidence)

    def imu_samples(self) -> Iterator[ImuSample]:
        """Raw IMU samples: specific force (m/s^2) and rate (rad/s), device frame."""
        return imu_events(self._imu_t, self._imu_gyro, self._imu_accel)

    def events(self) -> Iterator[Event]:
        return merge_by_time(self.frames(), self.imu_samples())

    def reference(self) -> Trajectory:
        """ARKit's camera poses (camera-to-world, OpenCV camera axes, ARKit world y-up)."""
        v = self._odometry
        poses = np.tile(np.eye(4), (v.shape[0], 1, 1))
        poses[:, :3, :3] = rotation_from_quat(v[:, 5:9])
        poses[:, :3, 3] = v[:, 2:5]
        return Trajectory(v[:, 0].copy(), poses, {"source": self.name, "world_frame": "arkit y-up"})
