"""Plain RGB-D folders: ``color/`` and ``depth/`` numbered images, optional ``pose.txt``.

Such folders carry no time stamps: frame i is put at ``i / rate_hz`` (30 Hz unless told),
and the metadata says the timing is nominal. Intrinsics and the depth scale (depth units per
metre) come from ``camera.yaml`` in the folder or from the constructor's options, which win.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import rotation_from_quat
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    depth_frame_mm,
    image_size,
    intrinsics_dict,
    read_depth_mm,
    read_image,
    read_table,
)
from iloco.types import Event, Intrinsics, RgbdFrame, Trajectory, clean_depth

NOMINAL_RATE_HZ = 30.0
COLOUR_DIRS = ("color", "colour", "rgb", "image")
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".tif", ".tiff"}
_CAMERA_KEYS = ("fx", "fy", "cx", "cy", "depth_scale", "rate_hz")


def _numbered(folder: Path) -> dict[int, Path]:
    out = {}
    for p in folder.iterdir():
        m = re.search(r"(\d+)$", p.stem)
        if p.suffix.lower() in IMAGE_SUFFIXES and m:
            out[int(m.group(1))] = p
    return out


def read_camera_yaml(path: Path) -> dict:
    """fx, fy, cx, cy, depth_scale, rate_hz (any subset) from a small YAML file."""
    import yaml

    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        raise SourceError(f"{path}{where}: not valid YAML ({err})") from None
    if not isinstance(data, dict):
        raise SourceError(f"{path}: expected a mapping of {', '.join(_CAMERA_KEYS)}")
    out = {}
    for key in _CAMERA_KEYS:
        if key in data:
            try:
                out[key] = float(data[key])
            except (TypeError, ValueError):
                raise SourceError(f"{path}: {key} is not a number: {data[key]!r}") from None
    return out


class RgbdFolderSource:
    """A folder of numbered colour and depth images as a :class:`~iloco.sources.Source`."""

    kind = "rgbd_folder"

    @staticmethod
    def looks_like(path: Path) -> bool:
        return (path / "depth").is_dir() and any((path / d).is_dir() for d in COLOUR_DIRS)

    def __init__(
        self,
        folder: str | Path,
        fx: float | None = None,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        depth_scale: float | None = None,
        rate_hz: float | None = None,
        camera: str | Path | None = None,
    ) -> None:
        self.folder = Path(folder)
        self.name = f"RGB-D folder {self.folder}"
        if not self.looks_like(self.folder):
            raise SourceError(f"{self.folder}: not an RGB-D folder (needs color/ and depth/)")
        warnings: list[str] = []
        camera_path = Path(camera) if camera is not None else self.folder / "camera.yaml"
        settings = read_camera_yaml(camera_path) if camera_path.is_file() else {}
        if camera is not None and not camera_path.is_file():
            raise SourceError(f"{camera_path}: no such camera file")
        given = {"fx": fx, "fy": fy, "cx": cx, "cy": cy, "depth_scale": depth_scale}
        settings.update({k: float(v) for k, v in given.items() if v is not None})
        if rate_hz is not None:
            settings["rate_hz"] = float(rate_hz)
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in settings]
        if missing:
            raise SourceError(
                f"{self.folder}: intrinsics {', '.join(missing)} unknown: put fx, fy, cx, cy "
                f"(and depth_scale) in {camera_path.name} or pass them as options"
            )
        if "depth_scale" not in settings:
            settings["depth_scale"] = 1000.0
            warnings.append("depth scale not given: assumed 1000 units per metre (mm)")
        self.rate_hz = settings.get("rate_hz", NOMINAL_RATE_HZ)
        self.depth_scale = settings["depth_scale"]

        colour_dir = next(self.folder / d for d in COLOUR_DIRS if (self.folder / d).is_dir())
        colour = _numbered(colour_dir)
        depth = _numbered(self.folder / "depth")
        numbers = sorted(set(colour) & set(depth))
        unpaired = len(set(colour) ^ set(depth))
        if unpaired:
            warnings.append(f"{unpaired} images without a partner of the same number dropped")
        if not numbers:
            raise SourceError(f"{self.folder}: no colour/depth image pair with the same number")
        self._pairs = [(colour[n], depth[n]) for n in numbers]
        w, h = image_size(self._pairs[0][0])
        self.intrinsics = Intrinsics(
            settings["fx"], settings["fy"], settings["cx"], settings["cy"], w, h
        )
        dw, dh = image_size(self._pairs[0][1])
        self._depth_size = (dw, dh)

        self._poses = None
        pose_path = self.folder / "pose.txt"
        if pose_path.is_file():
            table = read_table(pose_path, 7)
            warnings += table.warnings
            if len(table) != len(self._pairs):
                raise SourceError(
                    f"{pose_path}: {len(table)} poses for {len(self._pairs)} frames "
                    "(one pose per frame, in frame order, is expected)"
                )
            self._poses = table.values
        self._warnings = warnings

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self._pairs)) / self.rate_hz

    @property
    def metadata(self) -> dict:
        return {
            "source": "rgbd_folder",
            "device": "RGB-D camera (unknown)",
            "protocol": "numbered colour/depth images",
            "timing": "nominal",
            "nominal_rate_hz": self.rate_hz,
            "clock": f"none in the files: frame i at i / {self.rate_hz:g} s",
            "image_streams": ["colour", "depth"],
            "intrinsics": intrinsics_dict(self.intrinsics),
            "colour_resolution": [self.intrinsics.width, self.intrinsics.height],
            "depth_resolution": list(self._depth_size),
            "depth_scale": self.depth_scale,
            "depth_units": "uint16 mm"
            if self.depth_scale == 1000.0
            else f"1/{self.depth_scale:g} m",
            "world_frame": "unknown (pose.txt's)" if self._poses is not None else "first camera",
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        out = {"colour": self.times, "depth": self.times}
        if self._poses is not None:
            out["reference poses"] = self.times
        return out

    def frames(self) -> Iterator[RgbdFrame]:
        for t, (colour_path, depth_path) in zip(self.times, self._pairs, strict=True):
            colour = read_image(colour_path, "rgb")
            raw = read_depth_mm(depth_path)
            k = self.intrinsics
            if colour.shape[:2] != (k.height, k.width):
                raise SourceError(f"{colour_path}: size differs from the first colour image")
            if self.depth_scale == 1000.0:
                yield depth_frame_mm(float(t), k, raw, colour)
            else:
                depth = clean_depth(raw.astype(np.float32) / np.float32(self.depth_scale))
                yield RgbdFrame(float(t), k, colour, depth)

    def events(self) -> Iterator[Event]:
        return self.frames()

    def reference(self) -> Trajectory | None:
        """pose.txt's camera-to-world poses, at the frames' nominal times."""
        if self._poses is None:
            return None
        v = self._poses
        poses = np.tile(np.eye(4), (v.shape[0], 1, 1))
        poses[:, :3, :3] = rotation_from_quat(v[:, 3:7])
        poses[:, :3, 3] = v[:, 0:3]
        return Trajectory(self.times, poses, {"source": self.name, "timing": "nominal"})
