"""Finding a session in a saved map (``iloco run --load-map``): where the session's world sits
in the map's.

Every keyframe the front end makes (from the first, warm-up included) is looked up in the
map's keyframes as a loop candidate is (:mod:`iloco.loop.database`: the shipped words, L1
scores), the best few verified as a loop is (:func:`iloco.loop.verify.verify_visual`:
vision, then depth ICP), until ``consistent_detections`` detections within
``consistency_window_s`` agree, to ``consistency_tolerance``, on ``T_map_from_world`` (the map
keyframe's saved pose, the verified relative pose, the query's pose in the front end's
world), or one detection has ``strong_inliers`` visual inliers. From then on the answer is
fixed: the session reports its poses in the map's frame.

It runs on the tracking thread, so only until it has found the map, and on at most
``max_verified`` candidates a keyframe.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from numpy.typing import NDArray

from iloco.config import LoopClosingConfig
from iloco.estimates import KeyframeSnapshot
from iloco.geometry import invert_pose
from iloco.keyframes import Keyframe
from iloco.loop.verify import verify_visual
from iloco.maps import MapError, SavedMap
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.settings import IcpConfig, RgbdVoConfig
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.loop")


class MapRelocaliser:
    """The session's place in ``saved`` (see the module docstring)."""

    def __init__(
        self,
        saved: SavedMap,
        config: LoopClosingConfig,
        vo: RgbdVoConfig,
        icp: IcpConfig,
        strong_inliers: int = 100,
    ) -> None:
        from iloco.loop.database import BowDatabase
        from iloco.loop.vocabulary import default_vocabulary

        self.saved, self.config, self.vo, self.icp = saved, config, vo, icp
        #: A detection with this many visual inliers (and ICP's agreement) needs no second
        #: one: a phone that starts still makes its second keyframe seconds later.
        self.strong_inliers = int(strong_inliers)
        self.vocabulary = default_vocabulary()
        self.database = BowDatabase()
        for i, kf in enumerate(saved.keyframes):
            if kf.has_features:
                self.database.add(i, self.vocabulary.transform(kf.descriptors))
        #: ``T_map_from_world`` (the front end's world) once found.
        self.T_map_from_world: FloatArray | None = None
        self.found_at: float | None = None
        self.match: tuple[int, float] | None = None  # (map keyframe, query stamp) that settled it
        self._detections: list[tuple[float, FloatArray]] = []
        self.tried = 0
        self.verified = 0
        self.rejections: dict[str, int] = {}
        self.spent_s = 0.0

    @property
    def found(self) -> bool:
        return self.T_map_from_world is not None

    def snapshot(self, snap: KeyframeSnapshot) -> bool:
        """A front-end keyframe as the front end handed it out: whether the session is now
        found in the map."""
        if self.found or snap.K is None or len(snap.keypoints) == 0:
            return self.found
        query = Keyframe(-1, snap.t, snap.t, snap.T_world_from_cam, snap.K)
        query.keypoints = np.asarray(snap.keypoints, np.float32).reshape(-1, 2)
        query.descriptors = np.asarray(snap.descriptors, np.uint8).reshape(-1, 32)
        query.points_cam = np.asarray(snap.points_cam, float).reshape(-1, 3)
        return self.keyframe(query, snap.frame, snap.T_world_from_cam)

    def keyframe(self, query: Keyframe, frame: RgbdFrame, T_world_cam: FloatArray) -> bool:
        """A front-end keyframe (its features as ``query``, its pictures, its pose in the
        front end's world): whether the session is now found in the map."""
        if self.found or not query.has_features:
            return self.found
        t0 = time.perf_counter()
        try:
            bow = self.vocabulary.transform(query.descriptors)
            matches = self.database.query(bow, max_results=self.config.max_verified)
            for m in matches:
                self.tried += 1
                mk = self.saved.keyframes[m.entry]
                try:
                    mframe = self.saved.frame(m.entry)
                except MapError as err:
                    self._reject(f"map: {err}")
                    continue
                loop, why = verify_visual(query, frame, mk, mframe, self.config, self.vo, self.icp)
                if loop is None:
                    self._reject(why)
                    continue
                self.verified += 1
                T = mk.T_map_from_cam @ loop.T_match_from_query @ invert_pose(T_world_cam)
                strong = loop.inliers >= self.strong_inliers
                if strong or self._confirmed(frame.t, T):
                    self.T_map_from_world, self.found_at = T, frame.t
                    self.match = (mk.index, float(frame.t))
                    log.info("found in the map at %.2f s (map keyframe %d)", frame.t, mk.index)
                    return True
                break  # one detection per keyframe: the next keyframe confirms it
        finally:
            self.spent_s += time.perf_counter() - t0
        return False

    def _confirmed(self, t: float, T: FloatArray) -> bool:
        cfg = self.config
        self._detections = [
            (s, D) for s, D in self._detections if t - s <= cfg.consistency_window_s
        ]
        tol_m, tol_deg = cfg.consistency_tolerance
        agreeing = 0
        for _, D in self._detections:
            dt, dr = relative_motion(D, T)
            agreeing += dt <= tol_m and np.degrees(dr) <= tol_deg
        self._detections.append((t, T))
        return agreeing + 1 >= cfg.consistent_detections

    def _reject(self, why: str) -> None:
        key = why.split(" (")[0].split(":")[0] if why else "unknown"
        self.rejections[key] = self.rejections.get(key, 0) + 1

    def report(self) -> dict:
        return {
            "map": str(self.saved.path) if self.saved.path else None,
            "keyframes": len(self.saved.keyframes),
            "found": self.found,
            "found_at": self.found_at,
            "match": list(self.match) if self.match else None,
            "T_map_from_world": None if self.T_map_from_world is None
            else self.T_map_from_world.round(9).tolist(),
            "candidates_tried": self.tried,
            "verified": self.verified,
            "rejections": dict(self.rejections),
            "spent_s": self.spent_s,
        }  # fmt: skip
