"""TUM RGB-D benchmark folders: rgb.txt, depth.txt, groundtruth.txt, accelerometer.txt.

Colour and depth are taken by separate cameras at their own stamps: each colour image is
paired with the nearest depth image within :data:`MAX_DIFF` s (one-to-one, closest pairs
first, as the benchmark's associate.py does), and the frame takes the colour stamp. Depth
PNGs hold 5000 units per metre. The ground truth is the colour camera's optical frame
(OpenCV axes) in the motion-capture world. ``accelerometer.txt`` (the Kinect's, no gyro) is
listed but not emitted: an ``ImuSample`` needs an angular rate.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import rotation_from_quat
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    data_lines,
    image_size,
    intrinsics_dict,
    read_depth_mm,
    read_image,
    read_table,
    split_fields,
)
from iloco.types import Event, Intrinsics, RgbdFrame, Trajectory, clean_depth

MAX_DIFF = 0.02
DEPTH_FACTOR = 5000.0
#: The benchmark's suggested intrinsics for uncalibrated use (ROS default, 640x480).
DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Stamps and file names of a ``timestamp filename`` list (rgb.txt, depth.txt)."""
    stamps, names = [], []
    for no, text, _ in data_lines(path):
        fields = split_fields(text)
        try:
            if len(fields) != 2:
                raise ValueError(f"expected 2 fields, found {len(fields)}")
            stamps.append(float(fields[0]))
        except ValueError as err:
            raise SourceError(f"{path}:{no}: {err}: {text!r}") from None
        names.append(fields[1])
    return np.array(stamps), names


def associate(a: np.ndarray, b: np.ndarray, max_diff: float) -> list[tuple[int, int]]:
    """One-to-one pairs (i, j) with |a_i - b_j| <= max_diff, closest first, sorted by i."""
    candidates = []
    for i, t in enumerate(a):
        lo = int(np.searchsorted(b, t - max_diff, side="left"))
        hi = int(np.searchsorted(b, t + max_diff, side="right"))
        candidates += [(abs(t - b[j]), i, j) for j in range(lo, hi)]
    candidates.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


class TumRgbdSource:
    """A TUM RGB-D sequence folder as a :class:`~iloco.sources.Source`.

    ``intrinsics``: (fx, fy, cx, cy) of the sequence's camera (fr1, fr2 and fr3 differ);
    the benchmark's default ones, with a warning, when not given.
    """

    kind = "tum_rgbd"

    @staticmethod
    def looks_like(path: Path) -> bool:
        return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()

    def __init__(
        self,
        folder: str | Path,
        intrinsics: tuple[float, float, float, float] | None = None,
        max_diff: float = MAX_DIFF,
    ) -> None:
        self.folder = Path(folder)
        self.name = f"TUM RGB-D folder {self.folder}"
        if not self.looks_like(self.folder):
            raise SourceError(f"{self.folder}: not a TUM RGB-D folder (needs rgb.txt, depth.txt)")
        warnings: list[str] = []
        t_rgb, rgb = read_file_list(self.folder / "rgb.txt")
        t_depth, depth = read_file_list(self.folder / "depth.txt")
        o_rgb, o_depth = np.argsort(t_rgb, kind="stable"), np.argsort(t_depth, kind="stable")
        t_rgb, rgb = t_rgb[o_rgb], [rgb[i] for i in o_rgb]
        t_depth, depth = t_depth[o_depth], [depth[i] for i in o_depth]
        pairs = associate(t_rgb, t_depth, max_diff)
        if not pairs:
            raise SourceError(
                f"{self.folder}: no colour image has a depth image within {max_diff} s"
            )
        if len(pairs) < len(t_rgb):
            warnings.append(
                f"{len(t_rgb) - len(pairs)} colour images without depth within {max_diff} s dropped"
            )
        self._pairs = [(float(t_rgb[i]), rgb[i], depth[j]) for i, j in pairs]
        if intrinsics is None:
            intrinsics = DEFAULT_INTRINSICS
            warnings.append("intrinsics not given: the benchmark's default 525/525/319.5/239.5")
        w, h = image_size(self.folder / self._pairs[0][1])
        self.intrinsics = Intrinsics(*(float(v) for v in intrinsics), w, h)
        self._max_diff = max_diff

        self._truth = None
        gt = self.folder / "groundtruth.txt"
        if gt.is_file():
            table = read_table(gt, 8)
            warnings += table.warnings
            self._truth = table.values[np.argsort(table.values[:, 0], kind="stable")]
        self._accel_t = None
        acc = self.folder / "accelerometer.txt"
        if acc.is_file():
            table = read_table(acc, 4)
            warnings += table.warnings
            self._accel_t = np.sort(table.values[:, 0])
            warnings.append("accelerometer.txt has no gyro: not emitted as IMU samples")
        self._warnings = warnings

    @property
    def metadata(self) -> dict:
        return {
            "source": "tum_rgbd",
            "device": "Microsoft Kinect (TUM RGB-D benchmark)",
            "protocol": "tum rgb-d folder",
            "timing": "capture",
            "clock": "Unix epoch seconds; frame time = colour stamp",
            "image_streams": ["colour", "depth"],
            "intrinsics": intrinsics_dict(self.intrinsics),
            "colour_resolution": [self.intrinsics.width, self.intrinsics.height],
            "depth_factor": DEPTH_FACTOR,
            "depth_units": f"1/{DEPTH_FACTOR:g} m",
            "association_max_diff_s": self._max_diff,
            "world_frame": "motion-capture world (TUM groundtruth.txt)",
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        t = np.array([p[0] for p in self._pairs])
        out = {"colour": t, "depth": t}
        if self._accel_t is not None:
            out["accelerometer (not emitted)"] = self._accel_t
        if self._truth is not None:
            out["reference poses"] = self._truth[:, 0]
        return out

    def frames(self) -> Iterator[RgbdFrame]:
        for t, rgb, depth in self._pairs:
            colour = read_image(self.folder / rgb, "rgb")
            raw = read_depth_mm(self.folder / depth)
            metres = clean_depth(raw.astype(np.float32) / np.float32(DEPTH_FACTOR))
            yield RgbdFrame(t, self.intrinsics, colour, metres)

    def events(self) -> Iterator[Event]:
        return self.frames()

    def reference(self) -> Trajectory | None:
        if self._truth is None:
            return None
        v = self._truth
        poses = np.tile(np.eye(4), (v.shape[0], 1, 1))
        poses[:, :3, :3] = rotation_from_quat(v[:, 4:8])
        poses[:, :3, 3] = v[:, 1:4]
        return Trajectory(v[:, 0].copy(), poses, {"source": self.name})
