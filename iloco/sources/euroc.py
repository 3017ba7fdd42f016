"""EuRoC ASL folders (ETH's MAV datasets) as RGB-D: stereo rectification plus a matcher.

The grey stereo pair is rectified from the two ``sensor.yaml`` (radial-tangential
distortion, ``T_BS`` extrinsics) and matched with OpenCV's StereoSGBM; each frame is the
rectified left picture (grey replicated to RGB) with depth ``fx * baseline / disparity``, at
the rectified left camera. The IMU already gives specific force in its own (= body) frame.
Ground truth is the body's pose: it is moved to the rectified camera with cam0's ``T_BS`` and
the rectifying rotation ``R1``: ``T_world_from_rect = T_world_from_body @ T_BS @ [R1^T | 0]``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import invert_pose, rotation_from_quat
from iloco.sources.base import SourceError
from iloco.sources.dataset_io import (
    data_lines,
    imu_events,
    intrinsics_dict,
    merge_by_time,
    read_image,
    read_table,
    require_cv2,
    split_fields,
)
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, Trajectory

#: EuRoC's documented ADIS16448 noise (the folder has no imu0/sensor.yaml).
IMU_NOISE = {
    "gyro_noise_density": 1.6968e-4,
    "gyro_random_walk": 1.9393e-5,
    "accel_noise_density": 2.0e-3,
    "accel_random_walk": 3.0e-3,
    "rate_hz": 200.0,
}
GROUND_TRUTH_FILES = (
    ("mav0/state_groundtruth_estimate0/data.csv", "state"),
    ("groundtruth_state.csv", "state"),
    ("groundtruth_camrate_tum.txt", "tum"),
    ("groundtruth_200hz_tum.txt", "tum"),
)


def read_sensor_yaml(path: Path) -> dict:
    """A camera's ``sensor.yaml``: T_BS (4x4), K, distortion (k1 k2 p1 p2), resolution."""
    import yaml

    try:
        text = path.read_text()
    except OSError as err:
        raise SourceError(f"{path}: cannot read ({err.strerror})") from None
    # OpenCV's "%YAML:1.0" directive is not YAML that PyYAML accepts.
    lines = [line for line in text.splitlines() if not line.startswith("%YAML")]
    try:
        data = yaml.safe_load("\n".join(lines))
        T = np.array(data["T_BS"]["data"], dtype=float).reshape(4, 4)
        fu, fv, cu, cv = (float(v) for v in data["intrinsics"])
        dist = np.array(data["distortion_coefficients"], dtype=float)
        width, height = (int(v) for v in data["resolution"])
        model = data.get("distortion_model", "radial-tangential")
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as err:
        raise SourceError(f"{path}: not a readable EuRoC camera sensor.yaml ({err})") from None
    if model != "radial-tangential" or dist.size != 4:
        raise SourceError(
            f"{path}: distortion model {model!r} with {dist.size} coefficients "
            "(radial-tangential with 4 is supported)"
        )
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return {"T_BS": T, "K": K, "D": dist, "size": (width, height)}


def read_image_list(path: Path) -> dict[int, str]:
    """``timestamp [ns], filename`` rows of a camera's data.csv."""
    out = {}
    for no, text, _ in data_lines(path):
        fields = split_fields(text)
        try:
            if len(fields) != 2:
                raise ValueError(f"expected 2 fields, found {len(fields)}")
            out[int(fields[0])] = fields[1]
        except ValueError as err:
            raise SourceError(f"{path}:{no}: {err}: {text!r}") from None
    return out


class EurocSource:
    """A EuRoC ASL sequence folder (``mav0/`` and ground-truth files) as an RGB-D Source."""

    kind = "euroc"

    @staticmethod
    def looks_like(path: Path) -> bool:
        root = path / "mav0" if (path / "mav0").is_dir() else path
        return (root / "cam0" / "data.csv").is_file() and (root / "cam1" / "data.csv").is_file()

    def __init__(self, folder: str | Path, num_disparities: int = 64, block_size: int = 5) -> None:
        self.folder = Path(folder)
        self.name = f"EuRoC folder {self.folder}"
        if not self.looks_like(self.folder):
            raise SourceError(f"{self.folder}: not a EuRoC folder (needs mav0/cam0, mav0/cam1)")
        root = self.folder / "mav0" if (self.folder / "mav0").is_dir() else self.folder
        self._root = root
        warnings: list[str] = []
        self._cam = [read_sensor_yaml(root / c / "sensor.yaml") for c in ("cam0", "cam1")]
        lists = [read_image_list(root / c / "data.csv") for c in ("cam0", "cam1")]
        stamps = sorted(
            ns
            for ns in set(lists[0]) & set(lists[1])
            if (root / "cam0" / "data" / lists[0][ns]).is_file()
            and (root / "cam1" / "data" / lists[1][ns]).is_file()
        )
        unpaired = len(set(lists[0]) | set(lists[1])) - len(stamps)
        if unpaired:
            warnings.append(f"{unpaired} camera stamps without both images on disk dropped")
        if not stamps:
            raise SourceError(f"{root}: no stereo pair with both images on disk")
        self._pairs = [
            (ns, root / "cam0" / "data" / lists[0][ns], root / "cam1" / "data" / lists[1][ns])
            for ns in stamps
        ]
        self._num_disparities = int(num_disparities)
        self._block_size = int(block_size)
        self._rectify()

        imu = read_table(root / "imu0" / "data.csv", 7)
        warnings += imu.warnings
        v = imu.values[np.argsort(imu.values[:, 0], kind="stable")]
        self._imu = (v[:, 0] * 1e-9, v[:, 1:4].copy(), v[:, 4:7].copy())

        self._truth = None
        self._truth_file = None
        for name, form in GROUND_TRUTH_FILES:
            path = self.folder / name
            if path.is_file():
                self._truth = self._read_truth(path, form, warnings)
                self._truth_file = name
                break
        self._warnings = warnings

    def _rectify(self) -> None:
        cv2 = require_cv2()
        c0, c1 = self._cam
        T_c1_from_c0 = invert_pose(c1["T_BS"]) @ c0["T_BS"]
        size = c0["size"]
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
            c0["K"], c0["D"], c1["K"], c1["D"], size,
            T_c1_from_c0[:3, :3], T_c1_from_c0[:3, 3:4],
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=0,
        )  # fmt: skip
        self._maps = [
            cv2.initUndistortRectifyMap(c["K"], c["D"], R, P, size, cv2.CV_32FC1)
            for c, R, P in ((c0, R1, P1), (c1, R2, P2))
        ]
        self.intrinsics = Intrinsics(P1[0, 0], P1[1, 1], P1[0, 2], P1[1, 2], *size)
        self.baseline = float(-P2[0, 3] / P2[0, 0])
        # Body from rectified left camera: T_BS of cam0, then undo the rectifying rotation.
        T_c0_from_rect = np.eye(4)
        T_c0_from_rect[:3, :3] = R1.T
        self.T_body_from_camera = c0["T_BS"] @ T_c0_from_rect

    def _read_truth(self, path: Path, form: str, warnings: list[str]) -> np.ndarray:
        """(N, 8): t, position, quaternion (x, y, z, w) of the body in the world."""
        if form == "state":
            table = read_table(path, 17)
            v = table.values
            out = np.column_stack([v[:, 0] * 1e-9, v[:, 1:4], v[:, 5:8], v[:, 4]])
        else:
            table = read_table(path, 8)
            out = table.values
        warnings += table.warnings
        return out[np.argsort(out[:, 0], kind="stable")]

    @property
    def metadata(self) -> dict:
        return {
            "source": "euroc",
            "device": "EuRoC MAV VI-sensor (ETH ASL): stereo MT9M034 + ADIS16448",
            "protocol": "euroc asl folder",
            "timing": "capture",
            "clock": "sensor nanoseconds, in seconds",
            "image_streams": ["colour", "depth"],
            "colour": "rectified left grey picture replicated to RGB",
            "depth": f"OpenCV StereoSGBM, {self._num_disparities} disparities, "
            f"block {self._block_size}, baseline {self.baseline:.4f} m",
            "intrinsics": intrinsics_dict(self.intrinsics),
            "colour_resolution": [self.intrinsics.width, self.intrinsics.height],
            "depth_resolution": [self.intrinsics.width, self.intrinsics.height],
            "imu": "raw",
            "imu_frame": "EuRoC body = IMU (T_BS identity)",
            "imu_noise": IMU_NOISE,
            "T_body_from_camera": self.T_body_from_camera.tolist(),
            "gravity_removed": False,
            "world_frame": "Vicon world, gravity z-up",
            "reference_file": self._truth_file,
            "warnings": list(self._warnings),
        }

    def stream_times(self) -> dict[str, np.ndarray]:
        t = np.array([ns * 1e-9 for ns, _, _ in self._pairs])
        out = {"colour": t, "depth": t, "IMU raw": self._imu[0]}
        if self._truth is not None:
            out["reference poses"] = self._truth[:, 0]
        return out

    def _matcher(self):
        cv2 = require_cv2()
        b = self._block_size
        return cv2.StereoSGBM_create(
            minDisparity=0,
            numDisparities=self._num_disparities,
            blockSize=b,
            P1=8 * b * b,
            P2=32 * b * b,
            disp12MaxDiff=1,
            uniquenessRatio=10,
            speckleWindowSize=100,
            speckleRange=2,
            mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        )

    def depth_from_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectified left picture and its depth (metres, NaN where matching failed)."""
        cv2 = require_cv2()
        rect = [cv2.remap(img, mx, my, cv2.INTER_LINEAR) for img, (mx, my) in
                zip((left, right), self._maps, strict=True)]  # fmt: skip
        disparity = self._matcher().compute(rect[0], rect[1]).astype(np.float32) / 16.0
        depth = np.full(disparity.shape, np.nan, dtype=np.float32)
        ok = disparity > 0.5
        depth[ok] = np.float32(self.intrinsics.fx * self.baseline) / disparity[ok]
        return rect[0], depth

    def frames(self) -> Iterator[RgbdFrame]:
        for ns, left_path, right_path in self._pairs:
            grey, depth = self.depth_from_pair(
                read_image(left_path, "grey"), read_image(right_path, "grey")
            )
            colour = np.repeat(grey[:, :, None], 3, axis=2)
            yield RgbdFrame(ns * 1e-9, self.intrinsics, colour, depth)

    def imu_samples(self) -> Iterator[ImuSample]:
        return imu_events(*self._imu)

    def events(self) -> Iterator[Event]:
        return merge_by_time(self.frames(), self.imu_samples())

    def reference(self) -> Trajectory | None:
        """The rectified left camera's poses: ground truth of the body, moved by T_BS and R1."""
        if self._truth is None:
            return None
        v = self._truth
        body = np.tile(np.eye(4), (v.shape[0], 1, 1))
        body[:, :3, :3] = rotation_from_quat(v[:, 4:8])
        body[:, :3, 3] = v[:, 1:4]
        poses = body @ self.T_body_from_camera
        return Trajectory(v[:, 0].copy(), poses, {"source": self.name, "file": self._truth_file})
