"""The dense map of a session's keyframes: fused from the keyframe store with the optimised
poses, and fused again when a loop moves them.

:func:`fuse_keyframes` builds it once (the end of a run: ``iloco run --mesh``);
:class:`DenseFollower` keeps one up to date while the session runs (new keyframes fused as
they come, the whole map fused again after a "graph moved" event that moved a keyframe by more
than ``refuse_above_voxels``) on a worker process beside tracking, so tracking never waits for
it (Open3D holds the GIL while it works).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from numpy.typing import NDArray

from iloco.config import DenseMapConfig
from iloco.geometry import transform_points
from iloco.keyframes import GraphMoved, KeyframeStore
from iloco.mapping.export import View
from iloco.mapping.tsdf import DenseMap, Mesh, max_shift

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.mapping")


@dataclass
class FusionCost:
    """What fusing cost: frames fused, time per frame, refusions and their time."""

    fused: int = 0
    integrate_s: list[float] = field(default_factory=list)
    refusions: int = 0
    refuse_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict:
        per = self.integrate_s
        return {
            "fused": self.fused,
            "integrate_ms_median": float(np.median(per) * 1e3) if per else None,
            "integrate_ms_p90": float(np.percentile(per, 90) * 1e3) if per else None,
            "refusions": self.refusions,
            "refuse_s": [round(s, 3) for s in self.refuse_s],
        }


def keyframe_poses(
    store: KeyframeStore, online: bool = False, T_out_from_world: FloatArray | None = None
) -> dict[int, FloatArray]:
    """The poses of the keyframes that hold pictures: optimised (the graph's now), or as they
    were made (``online``: what a map that never followed the loops has); in another frame with
    ``T_out_from_world`` (a saved map's)."""
    poses: dict[int, FloatArray] = {}
    for kf in store:
        if not kf.has_images:
            continue
        T = store.pose_online(kf.index) if online else store.pose(kf.index)
        poses[kf.index] = T if T_out_from_world is None else T_out_from_world @ T
    return poses


def fuse_keyframes(
    store: KeyframeStore,
    config: DenseMapConfig | None = None,
    online: bool = False,
    T_out_from_world: FloatArray | None = None,
) -> tuple[DenseMap, FusionCost]:
    """Every keyframe with depth fused at its pose (see :func:`keyframe_poses`)."""
    dense = DenseMap(config)
    cost = FusionCost()
    if store.images is not None:
        store.images.flush()
    for index, T in keyframe_poses(store, online, T_out_from_world).items():
        try:
            frame = store.frame(index)
        except KeyError as err:  # its pictures could not be written (a full disk)
            log.warning("dense map: %s", err)
            continue
        start = time.perf_counter()
        dense.add(index, frame, T)
        cost.integrate_s.append(time.perf_counter() - start)
    cost.fused = len(dense)
    return dense, cost


def live_config(config: DenseMapConfig | None) -> DenseMapConfig:
    """The settings of the live map: the run's, at the live voxel size."""
    config = config or DenseMapConfig()
    return config.model_copy(update={"voxel_m": config.live_voxel_m})


class DenseTenant:
    """The live dense map where it runs (a worker process: Open3D holds the GIL while it
    fuses and meshes, so on a thread it would take turns with tracking). Frames come as the
    paths of the keyframe store's picture files, so requests stay small."""

    def __init__(self, config: dict, parent_pid: int | None = None) -> None:
        import os

        if parent_pid is not None and os.getpid() != parent_pid:
            # A process of its own: best effort, never ahead of tracking (never the caller's
            # process: a tenant built there must not renice the SLAM).
            os.environ["OMP_NUM_THREADS"] = "1"  # before Open3D loads: one core, not all
            os.nice(10)
        self.dense = DenseMap(DenseMapConfig(**config))
        self.paths: dict[int, str] = {}
        self.integrate_s: list[float] = []

    @staticmethod
    def _frame(path: str):
        from iloco.keyframes import frame_from_pictures

        with np.load(path) as data:
            return frame_from_pictures(data)

    def handle(self, method: str, args: tuple):
        if method == "add":
            key, path, T = args
            start = time.perf_counter()
            self.dense.add(key, self._frame(path), T)
            self.integrate_s.append(time.perf_counter() - start)
            self.paths[key] = path
            return None
        if method == "refuse":
            (poses,) = args
            start = time.perf_counter()
            self.dense.refuse(poses, lambda key: self._frame(self.paths[key]))
            return time.perf_counter() - start
        if method == "mesh":
            mesh = self.dense.mesh()
            per = self.integrate_s[:]
            return mesh, per
        raise ValueError(f"unknown request {method!r}")


class DenseFollower:
    """The session's dense map kept up to date beside tracking.

    Every ``update_period_s``, and at once after a "graph moved" event (on a thread of its
    own), it hands the keyframes whose pictures are on disk to a :class:`DenseTenant` on a
    worker (``dense.live_executor``: a process by default), and, when a fused keyframe's pose
    (``pose_of``) moved by more than ``refuse_above_voxels`` voxels, asks it to fuse
    everything again at the new poses; then asks for the mesh, and hands it to
    ``on_update(mesh, cost)`` when it comes (a viewer shows it). :meth:`final` is the map
    with every keyframe at the poses of now; :meth:`close` stops it.
    """

    def __init__(
        self,
        store: KeyframeStore,
        config: DenseMapConfig | None = None,
        on_update: Callable[[Mesh, FusionCost], None] | None = None,
        pose_of: Callable[[int], FloatArray] | None = None,
    ) -> None:
        from iloco.workers import BackEndWorker

        self.store = store
        #: A keyframe's pose as the map shows it (the store's optimised one by default; a
        #: session found in a saved map shows it in the map's frame).
        self.pose_of = pose_of or store.pose
        self.config = config or DenseMapConfig()
        self.period_s = self.config.update_period_s
        self.refuse_above_m = self.config.refuse_above_voxels * self.config.voxel_m
        self.on_update = on_update
        self.cost = FusionCost()
        #: The poses the tenant fused each keyframe at (what a move is measured against).
        self.poses: dict[int, FloatArray] = {}
        self.mesh: Mesh | None = None
        self._worker = BackEndWorker(
            "dense",
            partial(DenseTenant, self.config.model_dump(), os.getpid()),
            executor=self.config.live_executor, apply="asap",
            replay=False,  # a dead worker ends the live map, never reruns it on this thread
        )  # fmt: skip
        self._asked = 0
        self._next = 0  # the next keyframe index to look at
        self._wake = threading.Event()  # a "graph moved" event: update now, not next period
        self._stop = threading.Event()
        self._lock = threading.Lock()  # one step at a time (its thread and the final call)
        store.on_graph_moved(self._graph_moved)
        self._thread = threading.Thread(target=self._loop, name="iloco-dense", daemon=True)
        self._thread.start()

    def _graph_moved(self, event: GraphMoved) -> None:
        self._wake.set()

    def _loop(self) -> None:
        while True:
            self._wake.wait(self.period_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.step()
            except Exception:  # the map must never stop the session
                log.exception("dense map update failed")

    def step(self, wait: bool = False) -> bool:
        """Send what is new (and a refusion where the graph moved), ask for the mesh, take
        in the meshes that have come (all outstanding with ``wait``); whether a new mesh
        came."""
        with self._lock:
            if self._worker.dead:  # its death was logged: the live map stops there
                return False
            # Every step, not only after a "graph moved" event: the smoother's refinements
            # and a saved map found move the poses too (a few hundred small products).
            sent = self._refuse_if_moved()
            images = self.store.images
            while images is not None and self._next < len(self.store):
                kf = self.store[self._next]
                if kf.has_images:
                    path = images.path(kf.index)
                    if not path.is_file():
                        if kf.index in images.failed:
                            self._next += 1
                            continue
                        break  # not written yet: next time
                    T = self.pose_of(kf.index)
                    self._worker.call("add", kf.index, str(path), T)
                    self.poses[kf.index] = T
                    sent = True
                self._next += 1
            if sent:
                self._asked += 1
                self._worker.ask(self._asked, "mesh")
            results = self._worker.drain() if wait else self._worker.due()
            for result in results:
                self._took(result.value)
            return bool(results)

    def _took(self, value) -> None:
        mesh, integrate_s = value
        self.mesh = mesh
        self.cost.integrate_s = list(integrate_s)
        self.cost.fused = len(self.poses)
        if self.on_update is not None:
            self.on_update(mesh, self.cost)

    def _refuse_if_moved(self) -> bool:
        poses = {key: self.pose_of(key) for key in self.poses}
        if max_shift(self.poses, poses) <= self.refuse_above_m:
            return False
        self._worker.call("refuse", poses)
        self.poses = poses
        self.cost.refusions += 1
        return True

    def final(self) -> Mesh:
        """The map with every keyframe, at the poses of now (waited for)."""
        if self.store.images is not None:
            self.store.images.flush()
        with self._lock:
            if not self._worker.dead:
                self._asked += 1
                self._worker.ask(self._asked, "mesh")
        self.step(wait=True)
        return self.mesh if self.mesh is not None else DenseMap(self.config).mesh()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=30)
        self._worker.close()


def keyframe_views(store: KeyframeStore, T_out_from_world: FloatArray | None = None) -> list[View]:
    """The keyframes with colour as the view-synthesis exports take them: pictures, optimised
    pose, and their features (pixels in the kept colour picture, world points; those without
    depth left out)."""
    if store.images is not None:
        store.images.flush()
    views = []
    for kf in store:
        if not kf.has_images:
            continue
        try:
            frame = store.frame(kf.index)
        except KeyError:
            continue
        if frame.colour is None:
            continue
        T = store.pose(kf.index)
        if T_out_from_world is not None:
            T = T_out_from_world @ T
        keypoints = points = None
        if kf.has_features and kf.K is not None:
            ok = np.all(np.isfinite(kf.points_cam), axis=1)
            k, c = kf.K, frame.intrinsics  # the working picture's pixels -> the kept picture's
            uv = kf.keypoints[ok].astype(float)
            keypoints = np.stack(
                [(uv[:, 0] - k.cx) / k.fx * c.fx + c.cx, (uv[:, 1] - k.cy) / k.fy * c.fy + c.cy], 1
            ).astype(np.float32)
            points = transform_points(T, kf.points_cam[ok])
        views.append(View(kf.index, frame, T, keypoints, points))
    return views
