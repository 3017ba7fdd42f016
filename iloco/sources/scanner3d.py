"""3D Scanner App "All Data" exports: per-frame JSON (time, ARKit pose, intrinsics), depth,
confidence, and the colour JPEGs that exist (the app keeps only some of them).

Frames with a JPEG are RGB-D frames at the JPEG's resolution; the others are depth-only
frames with the depth map's intrinsics. Intrinsics change with focus: each frame uses its own.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import R_CAM_FROM_ARKITCAM
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    depth_frame_mm,
    image_size,
    intrinsics_dict,
    read_depth_mm,
    read_image,
)
from iloco.types import Event, Intrinsics, RgbdFrame, Trajectory

#: The picture size the app's intrinsics are given for.
INTRINSICS_SIZE = (1920, 1440)


class Scanner3dSource:
    """A 3D Scanner App "All Data" folder as a :class:`~iloco.sources.Source` (no IMU)."""

    kind = "scanner3d"

    @staticmethod
    def looks_like(path: Path) -> bool:
        return any(path.glob("frame_*.json")) and any(path.glob("depth_*.png"))

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.name = f"3D Scanner App folder {self.folder}"
        if not self.looks_like(self.folder):
            raise SourceError(
                f"{self.folder}: not a 3D Scanner App folder (needs frame_*.json, depth_*.png)"
            )
        warnings: list[str] = []
        records = []
        for path in sorted(self.folder.glob("frame_*.json")):
            records.append(self._read_json(path))
        times = np.array([r[1] for r in records])
        if np.any(np.diff(times) <= 0):
            warnings.append("frame times are not increasing; frames sorted by time")
            records.sort(key=lambda r: r[1])
        without_depth = [r[0] for r in records if not (self.folder / f"depth_{r[0]}.png").is_file()]
        if without_depth:
            warnings.append(f"{len(without_depth)} frames without depth_*.png dropped")
            records = [r for r in records if r[0] not in set(without_depth)]
        if not records:
            raise SourceError(f"{self.folder}: no frame has both a JSON and a depth PNG")
        self._records = records
        self._jpegs = {r[0] for r in records if (self.folder / f"frame_{r[0]}.jpg").is_file()}
        self._depth_size = image_size(self.folder / f"depth_{records[0][0]}.png")
        self._colour_size = (
            image_size(self.folder / f"frame_{min(self._jpegs)}.jpg") if self._jpegs else None
        )
        info = self.folder / "info.json"
        if info.is_file():
            try:
                n_images = json.loads(info.read_text()).get("numImages")
            except json.JSONDecodeError as err:
                raise SourceError(f"{info}:{err.lineno}: not JSON ({err.msg})") from None
            if isinstance(n_images, int) and n_images != len(records):
                warnings.append(
                    f"info.json says {n_images} images, the folder holds {len(records)} frames"
                )
        self._warnings = warnings

    def _read_json(self, path: Path) -> tuple[str, float, np.ndarray, np.ndarray]:
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise SourceError(f"{path}:{err.lineno}: not JSON ({err.msg})") from None
        try:
            t = float(data["time"])
            pose = np.array(data["cameraPoseARFrame"], dtype=float).reshape(4, 4)
            K = np.array(data["intrinsics"], dtype=float).reshape(3, 3)
        except (KeyError, ValueError, TypeError) as err:
            raise SourceError(
                f"{path}: missing or malformed time/pose/intrinsics ({err})"
            ) from None
        if not (np.isfinite(t) and np.all(np.isfinite(pose)) and np.all(np.isfinite(K))):
            raise SourceError(f"{path}: non-finite time, pose or intrinsics")
        return path.stem.removeprefix("frame_"), t, pose, K

    def _intrinsics(self, K: np.ndarray) -> Intrinsics:
        return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *INTRINSICS_SIZE)

    @property
    def metadata(self) -> dict:
        first = self._intrinsics(self._records[0][3])
        return {
            "source": "3d_scanner_app",
            "device": "LiDAR iPhone/iPad (3D Scanner App, All Data export)",
            "protocol": "3d scanner app folder",
            "timing": "capture",
            "clock": "seconds since boot (ARFrame timestamps)",
            "image_streams": (["colour"] if self._jpegs else []) + ["depth", "confidence"],
            "intrinsics": intrinsics_dict(first),
            "intrinsics_per_frame": True,
            "depth_intrinsics": intrinsics_dict(first.scaled(*self._depth_size)),
            "colour_resolution": list(self._colour_size) if self._colour_size else None,
            "depth_resolution": list(self._depth_size),
            "depth_units": "uint16 mm",
            "colour_frames": len(self._jpegs),
            "gravity_removed": False,
            "world_frame": "arkit y-up",
            "reference_camera_axes": "OpenCV (converted from ARKit's x right, y up, z back)",
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        """Time stamps per stream, without reading any image."""
        t = np.array([r[1] for r in self._records])
        colour = np.array([r[1] for r in self._records if r[0] in self._jpegs])
        out = {"depth": t, "confidence": t, "reference poses": t}
        if colour.size:
            out["colour"] = colour
        return out

    def frames(self) -> Iterator[RgbdFrame]:
        """RGB-D frames where a JPEG exists, depth-only frames elsewhere, read one at a time."""
        for key, t, _, K in self._records:
            depth_mm = read_depth_mm(self.folder / f"depth_{key}.png")
            k = self._intrinsics(K)
            conf_path = self.folder / f"conf_{key}.png"
            confidence = read_image(conf_path) if conf_path.is_file() else None
            if confidence is not None and confidence.shape != depth_mm.shape:
                raise SourceError(f"{conf_path}: shape {confidence.shape} is not the depth's")
            if key in self._jpegs:
                colour = read_image(self.folder / f"frame_{key}.jpg", "rgb")
                h, w = colour.shape[:2]
                if (w, h) != INTRINSICS_SIZE:
                    k = k.scaled(w, h)
                yield depth_frame_mm(t, k, depth_mm, colour, confidence)
            else:
                h, w = depth_mm.shape
                yield depth_frame_mm(t, k.scaled(w, h), depth_mm, None, confidence)

    def events(self) -> Iterator[Event]:
        return self.frames()

    def reference(self) -> Trajectory:
        """ARKit's camera poses, camera-to-world, converted to OpenCV camera axes."""
        t = np.array([r[1] for r in self._records])
        poses = np.array([r[2] for r in self._records])
        poses[:, :3, :3] = poses[:, :3, :3] @ R_CAM_FROM_ARKITCAM
        return Trajectory(t, poses, {"source": self.name, "world_frame": "arkit y-up"})
