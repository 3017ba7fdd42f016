"""The RGB-D VO's local mapping on a back-end worker, and its corrections taken back in.

Each new visual keyframe goes to a :class:`~iloco.odometry.local_map.LocalMap` on a
:class:`~iloco.workers.BackEndWorker` (a child process by default: the adjustment is numpy
that holds the GIL between its calls) with the tracker's measurements of it. Tracking never
waits for it: the refinement of keyframe ``k`` is applied when keyframe ``k + delay`` is made
(offline, deterministic) or when it is in (live). Applying it is a correction of the world
the keyframes after ``k`` were placed in: ``C = T_map(k) T_vo(k)^-1``, taken on the left by
every later keyframe the VO still tracks against and by its motion model, so the chain goes
on from the refined pose; refined earlier keyframes take their refined poses.

The tenant starts a new keyframe from its reference's refined pose and the tracker's
measurement (not the VO's pose of it, which has not yet seen the corrections on their way).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from functools import partial

import numpy as np
from numpy.typing import NDArray

from iloco.estimates import MapMeasurement, Measurement
from iloco.geometry import invert_pose, project_to_so3
from iloco.odometry.local_map import LocalMap, LocalMapConfig
from iloco.types import Intrinsics
from iloco.workers import BackEndWorker

FloatArray = NDArray[np.float64]

#: How many of the VO's newest keyframe poses are kept to correct (a result is never older).
_KEPT = 64


@dataclass(frozen=True)
class MapResult:
    """What the worker sends back for one keyframe (small: poses and counts)."""

    t: float
    poses: dict[float, FloatArray]
    measurement: tuple[float, FloatArray, FloatArray] | None
    counts: dict[str, float]
    #: The refined landmarks (M, 3, world) the keyframe observes: what a viewer shows.
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))


def orthonormal(T: FloatArray) -> FloatArray:
    """``T`` with its rotation projected onto SO(3): the tracker's poses carry a little
    rounding, and corrections composed onto them again and again would grow it (a
    correction from a pose that is not quite a rotation is not quite one either)."""
    out = np.array(T, dtype=float)
    out[:3, :3] = project_to_so3(out[:3, :3])
    return out


class LocalMapTenant:
    """The local map where the worker runs it."""

    def __init__(self, config: LocalMapConfig) -> None:
        self.map = LocalMap(config)

    def handle(self, method: str, args: tuple) -> MapResult | None:
        if method == "reset":
            self.map.reset()
            return None
        if method != "add_keyframe":
            raise ValueError(f"the local map has no request {method!r}")
        t, T_guess, K, uv, desc, octave, depth, measurements = args
        # Start from the reference's refined pose and the tracker's measurement, when the
        # map has the reference: the guess has not seen the corrections still on their way.
        for ref_t, T_ref_from_cam, _ in measurements[:1]:
            T_ref = self.map.keyframe_pose(ref_t)
            if T_ref is not None:
                T_guess = T_ref @ T_ref_from_cam
        u = self.map.add_keyframe(t, T_guess, K, uv, desc, octave, depth, measurements)
        counts = {
            "matched": u.matched,
            "merged": u.merged,
            "created": u.created,
            "culled_points": u.culled_points,
            "culled_keyframes": u.culled_keyframes,
            "window": u.window,
            "fixed": u.fixed,
            "landmarks": u.landmarks,
            "observations": u.observations,
            "iterations": u.iterations,
            "map_landmarks": self.map.num_landmarks,
            "map_keyframes": len(self.map),
        }
        points = self.map.landmarks_seen_by(u.t).astype(np.float32)
        return MapResult(u.t, u.poses, u.measurement, counts, points)


@dataclass
class Correction:
    """One refinement as the VO applies it: ``C`` on the left for keyframes after ``t``,
    ``poses`` (refined) for the keyframes up to it."""

    t: float
    C: FloatArray
    poses: dict[float, FloatArray]
    measurement: MapMeasurement | None
    points: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))

    def pose(self, t: float, T_world: FloatArray) -> FloatArray:
        """Where a keyframe (or frame) at ``t`` placed at ``T_world`` goes."""
        if t > self.t:
            return orthonormal(self.C @ T_world)
        refined = self.poses.get(t)
        return T_world if refined is None else refined.copy()


class LocalMapping:
    """The VO's side of its local map: keyframes sent, corrections handed back."""

    def __init__(
        self,
        config: LocalMapConfig,
        executor: str = "process",
        apply: str = "deterministic",
        delay: int = 2,
        deadline_s: float = 1.0,
    ) -> None:
        self.worker = BackEndWorker(
            "local-map",
            partial(LocalMapTenant, config),
            executor=executor,  # type: ignore[arg-type]
            apply=apply,  # type: ignore[arg-type]
            delay=delay,
            deadline_s=deadline_s,
        )
        self._index = -1
        self._poses: OrderedDict[float, FloatArray] = OrderedDict()  # the VO's, corrected
        #: Per applied result: its counts and compute time (for the run's statistics).
        self.results: list[dict] = []

    def keyframe(
        self,
        t: float,
        T_world: FloatArray,
        K: Intrinsics,
        uv: FloatArray,
        descriptors: NDArray[np.uint8],
        octave: NDArray,
        depth: FloatArray,
        measurements: tuple[Measurement, ...],
    ) -> list[Correction]:
        """A new keyframe to the map; the corrections due now (oldest first)."""
        self._index += 1
        self._poses[float(t)] = np.array(T_world, float)
        while len(self._poses) > _KEPT:
            self._poses.popitem(last=False)
        meas = tuple(
            (float(m.ref_t), np.array(m.T_ref_from_cam, float), np.array(m.covariance, float))
            for m in measurements
        )
        self.worker.ask(
            self._index,
            "add_keyframe",
            float(t),
            np.array(T_world, float),
            K,
            np.array(uv, float),
            np.array(descriptors, np.uint8),
            np.array(octave, np.int32),
            np.array(depth, float),
            meas,
        )
        return self._corrections(self.worker.due(self._index))

    def lost(self) -> list[Correction]:
        """Tracking was lost: the corrections still due, and the map starts again."""
        out = self._corrections(self.worker.drain())
        self.worker.call("reset")
        self._poses.clear()
        return out

    def finish(self) -> list[Correction]:
        """The stream ended: every correction still due, and the worker stopped."""
        return self._corrections(self.worker.release())

    def close(self) -> None:
        self.worker.close()

    def _corrections(self, results) -> list[Correction]:
        out = []
        for res in results:
            r: MapResult = res.value
            self.results.append({**r.counts, "compute_s": res.compute_s})
            T_vo = self._poses.get(r.t)
            if T_vo is None:  # the map was reset since: nothing left to correct
                continue
            C = orthonormal(r.poses[r.t] @ invert_pose(orthonormal(T_vo)))
            measurement = None
            if r.measurement is not None:
                ref_t, T_ref_from_cam, cov = r.measurement
                measurement = MapMeasurement(r.t, ref_t, T_ref_from_cam, cov)
            corr = Correction(r.t, C, r.poses, measurement, np.asarray(r.points, float))
            for t in self._poses:
                self._poses[t] = corr.pose(t, self._poses[t])
            out.append(corr)
        return out

    def stats(self) -> dict:
        """The run's figures: per keyframe compute (median, total), window and map sizes."""
        if not self.results:
            return {"keyframes": 0}
        comp = np.array([r["compute_s"] for r in self.results])
        last = self.results[-1]

        def mean(key: str) -> float:
            return float(np.mean([r[key] for r in self.results]))

        return {
            "keyframes": len(self.results),
            "median_ms": float(np.median(comp) * 1e3),
            "p95_ms": float(np.percentile(comp, 95) * 1e3),
            "total_s": float(comp.sum()),
            "mean_window": mean("window"),
            "mean_fixed": mean("fixed"),
            "mean_matched": mean("matched"),
            "merged": int(sum(r["merged"] for r in self.results)),
            "culled_points": int(sum(r["culled_points"] for r in self.results)),
            "culled_keyframes": int(sum(r["culled_keyframes"] for r in self.results)),
            "map_landmarks": int(last["map_landmarks"]),
            "map_keyframes": int(last["map_keyframes"]),
            "worker": self.worker.stats.as_dict(),
        }


__all__ = ["Correction", "LocalMapTenant", "LocalMapping", "MapResult"]
