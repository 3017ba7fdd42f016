"""The iLoco server's own recordings: ``video_data_X.npy`` and ``imu_data_X.npy`` beside it.

``video_data`` holds one row per picture: ``timestamp``, ``fx fy cx cy`` as the app sent
them (for its 1920x1080 video), ``bgr`` 180x320x3 and ``depth`` float16 metres 180x320.
``imu_data`` holds CoreMotion's fused ``acc`` (userAcceleration, g) and ``gyro`` (rad/s).
Stamps are the app's send times; gravity is removed, so the world is the first camera's.
Arrays are memory-mapped: nothing is read until a frame is asked for.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import R_CAM_FROM_DEV
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import device_motion_sample, intrinsics_dict, merge_by_time
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory, clean_depth

#: The picture size the app's intrinsics refer to (its 1920x1080 video format).
REFERENCE_SIZE = (1920, 1080)
VIDEO_FIELDS = ("timestamp", "fx", "fy", "cx", "cy", "bgr", "depth")
IMU_FIELDS = ("timestamp", "acc", "gyro")


def _load(path: Path, fields: tuple[str, ...]) -> np.ndarray:
    try:
        data = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as err:
        raise SourceError(f"{path}: not a readable .npy array ({err})") from None
    names = data.dtype.names or ()
    missing = [f for f in fields if f not in names]
    if missing:
        raise SourceError(f"{path}: structured array lacks fields {', '.join(missing)}")
    return data


class IlocoNpySource:
    """An iLoco server recording (video_data_X.npy, imu_data_X.npy) as a Source."""

    kind = "iloco_npy"

    @staticmethod
    def looks_like(path: Path) -> bool:
        if path.is_dir():
            return len(list(path.glob("video_data_*.npy"))) == 1
        return path.suffix == ".npy" and path.name.startswith("video_data")

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if path.is_dir():
            found = sorted(path.glob("video_data_*.npy"))
            if len(found) != 1:
                raise SourceError(f"{path}: expected one video_data_*.npy, found {len(found)}")
            path = found[0]
        self.path = path
        self.name = f"iLoco server recording {self.path}"
        warnings: list[str] = []
        self._video = _load(path, VIDEO_FIELDS)
        if self._video.shape[0] == 0:
            raise SourceError(f"{path}: no frames")
        imu_path = path.with_name(re.sub(r"^video_data", "imu_data", path.name))
        self._imu = None
        if imu_path.is_file():
            self._imu = _load(imu_path, IMU_FIELDS)
        else:
            warnings.append(f"{imu_path.name} not found: no IMU")
        h, w = self._video["depth"].shape[1:3]
        bh, bw = self._video["bgr"].shape[1:3]
        first = self._video[0]
        k = Intrinsics(
            float(first["fx"]),
            float(first["fy"]),
            float(first["cx"]),
            float(first["cy"]),
            *REFERENCE_SIZE,
        )
        # The app does not say what size its intrinsics are for: check cx is near the middle.
        self._ref_size = REFERENCE_SIZE
        if abs(k.cx - REFERENCE_SIZE[0] / 2) > 0.1 * REFERENCE_SIZE[0]:
            ref_w = 2.0 * k.cx
            self._ref_size = (ref_w, ref_w * bh / bw)
            warnings.append(
                f"cx={k.cx:.1f} is not near half of 1920: intrinsics taken as for "
                f"{ref_w:.0f}x{ref_w * bh / bw:.0f}"
            )
        self._colour_size = (int(bw), int(bh))
        self._depth_size = (int(w), int(h))
        t = np.asarray(self._video["timestamp"], dtype=float)
        self._order = np.argsort(t, kind="stable")
        if np.any(np.diff(t) < 0):
            warnings.append("video_data time stamps go backwards; sorted")
        self._warnings = warnings

    def _intrinsics(self, row: np.void, size: tuple[int, int]) -> Intrinsics:
        sx, sy = size[0] / self._ref_size[0], size[1] / self._ref_size[1]
        return Intrinsics(
            float(row["fx"]) * sx,
            float(row["fy"]) * sy,
            (float(row["cx"]) + 0.5) * sx - 0.5,
            (float(row["cy"]) + 0.5) * sy - 0.5,
            *size,
        )

    @property
    def metadata(self) -> dict:
        first = self._video[self._order[0]]
        return {
            "source": "iloco_npy",
            "device": "LiDAR iPhone (iLoco app via the iLoco server)",
            "protocol": "iphone-stream-v1 (server .npy)",
            "timing": "send",
            "clock": "CACurrentMediaTime at send, seconds since boot",
            "image_streams": ["colour", "depth"],
            "intrinsics": intrinsics_dict(self._intrinsics(first, self._colour_size)),
            "colour_resolution": list(self._colour_size),
            "depth_resolution": list(self._depth_size),
            "depth_units": "float16 m",
            "imu": "fused",
            "imu_frame": "CoreMotion device",
            "gravity_removed": True,
            "R_cam_from_dev": R_CAM_FROM_DEV.tolist(),
            "world_frame": "first camera (gravity removed: not observable)",
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        t = np.sort(np.asarray(self._video["timestamp"], dtype=float))
        out = {"colour": t, "depth": t}
        if self._imu is not None:
            out["IMU device motion"] = np.sort(np.asarray(self._imu["timestamp"], dtype=float))
        return out

    def frames(self) -> Iterator[RgbdFrame]:
        for i in self._order:
            row = self._video[i]
            colour = np.ascontiguousarray(np.asarray(row["bgr"])[:, :, ::-1])
            depth = clean_depth(np.asarray(row["depth"]))
            k = self._intrinsics(row, self._colour_size)
            yield RgbdFrame(float(row["timestamp"]), k, colour, depth)

    def imu_samples(self) -> Iterator[ImuSample]:
        if self._imu is None:
            return
        order = np.argsort(np.asarray(self._imu["timestamp"], dtype=float), kind="stable")
        for i in order:
            row = self._imu[i]
            yield device_motion_sample(float(row["timestamp"]), row["gyro"], row["acc"], None)

    def events(self) -> Iterator[Event]:
        return merge_by_time(self.frames(), self.imu_samples())

    def reference(self) -> Trajectory | None:
        return None
