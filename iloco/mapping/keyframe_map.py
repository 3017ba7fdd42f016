"""The dense map of a session's keyframes: fused from the keyframe store with the optimised
poses, and fused again when a loop moves them.

:func:`fuse_keyframes` builds it once (the end of a run: ``iloco run --mesh``);
:class:`DenseFollower` keeps one up to date while the session runs (new keyframes fused as
they come, the whole map fused again after a "graph moved" event that moved a keyframe by more
than ``refuse_above_voxels``), on its own thread beside tracking, so tracking never waits for it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from iloco.config import DenseMapConfig
from iloco.keyframes import GraphMoved, KeyframeStore
from iloco.mapping.tsdf import DenseMap, Mesh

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


class DenseFollower:
    """The session's dense map kept up to date on a worker thread.

    Every ``update_period_s`` it fuses the keyframes added since, and after a "graph moved"
    event (or when asked for the final mesh) fuses everything again if a keyframe moved by more
    than ``refuse_above_voxels`` voxels. ``on_update(mesh, cost)`` is called from the worker
    after each change (a viewer shows it). :meth:`close` stops it.
    """

    def __init__(
        self,
        store: KeyframeStore,
        config: DenseMapConfig | None = None,
        on_update: Callable[[Mesh, FusionCost], None] | None = None,
    ) -> None:
        self.store = store
        self.config = config or DenseMapConfig()
        self.period_s = self.config.update_period_s
        self.refuse_above_m = self.config.refuse_above_voxels * self.config.voxel_m
        self.on_update = on_update
        self.dense = DenseMap(self.config)
        self.cost = FusionCost()
        self._next = 0  # the next keyframe index to look at
        self._moved = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()  # one fusion at a time (worker and final call)
        store.on_graph_moved(self._graph_moved)
        self._thread = threading.Thread(target=self._loop, name="iloco-dense", daemon=True)
        self._thread.start()

    def _graph_moved(self, event: GraphMoved) -> None:
        self._moved.set()

    def _loop(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                if self.step():
                    if self.on_update is not None:
                        self.on_update(self.dense.mesh(), self.cost)
            except Exception:  # the map must never stop the session
                log.exception("dense map update failed")

    def step(self) -> bool:
        """Fuse what is new, fuse again what moved; whether the map changed."""
        with self._lock:
            changed = False
            if self._moved.is_set():
                self._moved.clear()
                changed |= self._refuse_if_moved()
            while self._next < len(self.store):
                kf = self.store[self._next]
                if kf.has_images:
                    try:
                        frame = self.store.frame(kf.index)
                    except KeyError:
                        self._next += 1
                        continue
                    start = time.perf_counter()
                    self.dense.add(kf.index, frame, self.store.pose(kf.index))
                    self.cost.integrate_s.append(time.perf_counter() - start)
                    changed = True
                    time.sleep(0)  # the engine holds the GIL: let tracking in between frames
                self._next += 1
            self.cost.fused = len(self.dense)
            return changed

    def _refuse_if_moved(self) -> bool:
        poses = {key: self.store.pose(key) for key in self.dense.poses}
        if self.dense.max_shift(poses) <= self.refuse_above_m:
            return False
        start = time.perf_counter()
        self.dense.refuse(poses, self.store.frame)
        self.cost.refusions += 1
        self.cost.refuse_s.append(time.perf_counter() - start)
        return True

    def final(self) -> Mesh:
        """The map with every keyframe, at the poses of now."""
        self._moved.set()
        if self.store.images is not None:
            self.store.images.flush()
        self.step()
        return self.dense.mesh()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)
