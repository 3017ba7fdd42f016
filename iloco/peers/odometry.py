"""The peers as front ends: each turns a frame into its library's input and chains the
library's frame-to-frame motions into camera poses (the first camera is the world)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.estimates import PoseEstimate, TrackingState
from iloco.geometry import backproject_depth_map
from iloco.optional import require
from iloco.types import Event, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PeerSettings:
    """The settings each peer runs with (its documentation's recommendations for RGB-D).

    ``voxel_m``: KISS-ICP's map voxel and Open3D ICP's down-sampling (5 cm: KISS-ICP's
    indoor advice is 1/100 of the range, 5 m here, and finer costs far more per frame);
    ``max_range_m``: the phone LiDAR's; ``min_confidence``: depth pixels kept where the source
    has a confidence map (ARKit's 2 is "high"); ``icp_distance_m``: Open3D ICP's
    correspondence distance (about twice the voxel, as its tutorial sets it);
    ``rgbd_max_depth_m``: Open3D's RGB-D odometry's depth cut-off (its default is 4 m).
    """

    voxel_m: float = 0.05
    max_range_m: float = 5.0
    min_range_m: float = 0.1
    min_confidence: int = 2
    icp_distance_m: float = 0.1
    rgbd_max_depth_m: float = 4.0


def depth_cloud(frame: RgbdFrame, settings: PeerSettings) -> FloatArray:
    """The frame's depth as camera-frame points (n, 3): finite, within range, confident."""
    if frame.depth is None:
        raise ValueError("this peer needs depth")
    points = backproject_depth_map(frame.depth, frame.depth_intrinsics).reshape(-1, 3)
    keep = np.isfinite(points[:, 2])
    keep &= (points[:, 2] >= settings.min_range_m) & (points[:, 2] <= settings.max_range_m)
    if frame.confidence is not None:
        keep &= frame.confidence.reshape(-1) >= settings.min_confidence
    return points[keep]


class _ChainedOdometry:
    """Poses from frame-to-frame motions ``T_prev_from_cur``; a failed step keeps the pose."""

    mode = "peer"

    def __init__(self) -> None:
        self._times: list[float] = []
        self._poses: list[FloatArray] = []
        self._prev_t: float | None = None

    def _emit(self, t: float, T_prev_from_cur: FloatArray | None) -> PoseEstimate:
        pose = (
            np.eye(4)
            if not self._poses
            else self._poses[-1] @ (np.eye(4) if T_prev_from_cur is None else T_prev_from_cur)
        )
        ok = T_prev_from_cur is not None or not self._poses
        ref_t = self._prev_t
        self._times.append(t)
        self._poses.append(pose)
        self._prev_t = t
        return PoseEstimate(
            t,
            pose,
            TrackingState.OK if ok else TrackingState.LOST,
            ref_t=ref_t if T_prev_from_cur is not None else None,
            T_ref_from_cam=T_prev_from_cur,
        )

    def trajectory(self) -> Trajectory:
        n = len(self._times)
        return Trajectory(np.array(self._times), np.array(self._poses).reshape(n, 4, 4))


class KissIcpOdometry(_ChainedOdometry):
    """KISS-ICP (``kiss-icp``, MIT) on each depth map as a point cloud, as a LiDAR scan.

    Its own defaults but the map voxel, the range and deskewing (a depth map is one instant,
    so there is nothing to deskew)."""

    mode = "kiss-icp"

    def __init__(self, settings: PeerSettings | None = None) -> None:
        super().__init__()
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError as err:
            raise ImportError("the KISS-ICP peer needs pip install 'iloco[bench]'") from err
        self.settings = settings or PeerSettings()
        config = KISSConfig()
        config.data.deskew = False
        config.data.max_range = self.settings.max_range_m
        config.data.min_range = self.settings.min_range_m
        config.mapping.voxel_size = self.settings.voxel_m
        self._kiss = KissICP(config)
        self._last = np.eye(4)

    def process(self, event: Event) -> PoseEstimate | None:
        if not isinstance(event, RgbdFrame) or event.depth is None:
            return None
        points = depth_cloud(event, self.settings)
        self._kiss.register_frame(points, np.zeros(len(points)))
        pose = np.asarray(self._kiss.last_pose, dtype=float)
        step = np.linalg.inv(self._last) @ pose
        self._last = pose
        return self._emit(event.t, step if self._poses else None)


class _Open3dOdometry(_ChainedOdometry):
    """What both Open3D peers do: each frame made into the library's input, registered to
    the previous one from the last motion, the step kept when Open3D reports success."""

    def __init__(self, settings: PeerSettings | None = None) -> None:
        super().__init__()
        self._o3d = require("dense", "the Open3D peers")
        self.settings = settings or PeerSettings()
        self._prev = None
        self._motion = np.eye(4)

    def _takes(self, frame: RgbdFrame) -> bool:
        return frame.depth is not None

    def _prepare(self, frame: RgbdFrame):
        raise NotImplementedError

    def _register(self, frame: RgbdFrame, current, previous) -> FloatArray | None:
        """``T_prev_from_cur`` from the previous input to the current one, or None."""
        raise NotImplementedError

    def process(self, event: Event) -> PoseEstimate | None:
        if not isinstance(event, RgbdFrame) or not self._takes(event):
            return None
        current = self._prepare(event)
        step = None if self._prev is None else self._register(event, current, self._prev)
        if step is not None:
            self._motion = step
        self._prev = current
        return self._emit(event.t, step)


class Open3dIcpOdometry(_Open3dOdometry):
    """Open3D's point-to-plane ICP between consecutive depth clouds, down-sampled to the
    voxel, normals from a hybrid radius search, the last motion as the initial guess."""

    mode = "open3d-icp"

    def _prepare(self, frame: RgbdFrame):
        o3d = self._o3d
        cloud = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(depth_cloud(frame, self.settings))
        )
        cloud = cloud.voxel_down_sample(self.settings.voxel_m)
        cloud.estimate_normals(
            o3d.geometry.KDTreeSearchParamHybrid(radius=2 * self.settings.voxel_m, max_nn=30)
        )
        return cloud

    def _register(self, frame: RgbdFrame, current, previous) -> FloatArray | None:
        if len(current.points) < 10 or len(previous.points) < 10:
            return None
        reg = self._o3d.pipelines.registration
        result = reg.registration_icp(
            current,
            previous,
            self.settings.icp_distance_m,
            self._motion,
            reg.TransformationEstimationPointToPlane(),
        )
        return np.asarray(result.transformation, dtype=float) if result.fitness > 0 else None


class Open3dRgbdOdometry(_Open3dOdometry):
    """Open3D's RGB-D odometry with its hybrid (photometric + geometric) term, frame to
    frame, its default options but the depth cut-off; colour is resized to the depth map."""

    mode = "open3d-rgbd"

    def _takes(self, frame: RgbdFrame) -> bool:
        return frame.depth is not None and frame.colour is not None

    def _prepare(self, frame: RgbdFrame):
        import cv2

        o3d = self._o3d
        depth = np.nan_to_num(frame.depth, nan=0.0).astype(np.float32)
        h, w = depth.shape
        colour = cv2.resize(frame.colour, (w, h), interpolation=cv2.INTER_AREA)
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(colour)),
            o3d.geometry.Image(depth),
            depth_scale=1.0,
            depth_trunc=self.settings.rgbd_max_depth_m,
            convert_rgb_to_intensity=True,
        )

    def _register(self, frame: RgbdFrame, current, previous) -> FloatArray | None:
        odometry = self._o3d.pipelines.odometry
        K = frame.depth_intrinsics
        camera = self._o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
        option = odometry.OdometryOption()
        option.depth_max = self.settings.rgbd_max_depth_m
        ok, T, _ = odometry.compute_rgbd_odometry(
            current,
            previous,
            camera,
            self._motion,
            odometry.RGBDOdometryJacobianFromHybridTerm(),
            option,
        )
        return np.asarray(T, dtype=float) if ok else None


#: name -> its front end (what each needs of a source: ``bench/run.py``'s ``METHODS``).
PEERS: dict[str, Callable[[PeerSettings | None], _ChainedOdometry]] = {
    "open3d-rgbd": Open3dRgbdOdometry,
    "open3d-icp": Open3dIcpOdometry,
    "kiss-icp": KissIcpOdometry,
}


def make_peer(name: str, settings: PeerSettings | None = None) -> _ChainedOdometry:
    """The peer called ``name`` (a key of :data:`PEERS`)."""
    if name not in PEERS:
        raise ValueError(f"unknown peer {name!r}; choose one of {', '.join(PEERS)}")
    return PEERS[name](settings)
