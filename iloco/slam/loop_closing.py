"""The Slam's side of loop closing: keyframes to the loop closer, its loops through the pose
graph's gates into the graph, and the correction that reaches the online pose.

The closer (:class:`iloco.loop.closer.LoopCloser`) runs on a worker thread beside tracking
and hands back verified, confirmed loops. Here, where the pose graph is, each one is judged
against the graph before it joins it:

- **chi-square**: the loop's relative pose against the graph's prediction (the latest
  solution for the older keyframe; for the new one, the latest solved keyframe moved on by the
  odometry), in the sum of the loop's covariance and the odometry chain's between the two
  keyframes, widened by ``drift_per_metre`` of path (the smoother's covariances are its own
  view of its error, and a chain of them is optimistic);
- **tilt**: where the world is gravity-aligned, the loop may not tilt the new keyframe by
  more than ``max_tilt_deg``: the IMU sees roll and pitch, so a loop that disagrees is wrong;

then goes in as a robust (Cauchy) between-factor with a floored covariance, its kernel
scaled so that the correction it asks for is inside it (else a true loop after drift is
weighed down before the optimisation can follow it), and the graph is optimised. The graph
itself takes out a loop whose residual stays above three sigma after the optimisation
(:class:`iloco.backend.pose_graph.PoseGraph`).

**map-from-odometry.** The smoother's (odometry) world does not jump; the graph's does. The
online pose is the odometry's moved by ``T_map_from_odom``, which changes only when a
solution after a loop is applied, so that a jump in the map is one jump, published as its
own transform.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from iloco.backend.smoother import CAUCHY_K
from iloco.config import LoopClosingConfig, WorkersConfig
from iloco.geometry import adjoint, invert_pose, se3_log
from iloco.keyframes import GraphMoved, KeyframeStore
from iloco.loop.closer import LoopCloser
from iloco.loop.verify import VerifiedLoop
from iloco.odometry.pose_solvers import relative_motion
from iloco.workers import BackEndWorker

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.loop")


@dataclass
class LoopRecord:
    """One loop as ``run.json`` keeps it."""

    event: dict
    accepted: bool


@dataclass
class LoopClosingState:
    records: list[LoopRecord] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)


class LoopClosing:
    """Loop closing for one Slam.

    ``graph``: the Slam's :class:`~iloco.slam.graph_worker.PoseGraphOnWorker`; ``store``: its
    keyframe store; ``odometry_pose(index)``: a keyframe's device pose when it was made (the
    smoother's); ``T_dev_from_cam``: the extrinsics; ``closer``: the tenant. Set
    ``gravity_aligned`` where the world's z is up (raw IMU): the tilt gate applies there.
    """

    def __init__(
        self,
        config: LoopClosingConfig,
        workers: WorkersConfig,
        apply: str,
        graph,
        store: KeyframeStore,
        odometry_pose,
        T_dev_from_cam: FloatArray,
        closer: LoopCloser,
    ) -> None:
        self.config = config
        self.graph = graph
        self.store = store
        self._odometry_pose = odometry_pose
        self.T_dev_from_cam = np.asarray(T_dev_from_cam, float)
        self._T_cam_from_dev = invert_pose(self.T_dev_from_cam)
        self._Ad = adjoint(self.T_dev_from_cam)
        self.gravity_aligned = False
        #: The tenant, shared with its worker thread (it reads the store in place).
        self.closer = closer
        self.worker = BackEndWorker(
            "loop-closing",
            lambda: closer,
            executor=config.executor,
            apply=apply,
            delay=workers.delay_keyframes,
            deadline_s=workers.deadline_s,
        )
        self.state = LoopClosingState()
        #: The online pose's correction: ``T_map_from_odom`` (device poses; identity until a
        #: loop moves the graph).
        self.T_map_from_odom = np.eye(4)
        self._awaiting: int | None = None  # the keyframe whose solution follows a new loop
        self._accepted = 0
        self._seen: dict[int, FloatArray] = {}  # keyframe positions at the last move

    # --- requests --------------------------------------------------------------------------
    def keyframe_made(self, index: int, relocalise_before: int | None = None) -> None:
        """Keyframe ``index`` is in the store: asked about when it has pictures; the loops
        due by now applied. ``relocalise_before``: the Slam is relocalising, and every
        keyframe before this one (the map before the loss) is a candidate, however recent."""
        if self.store[index].has_images:
            self.worker.ask(index, "keyframe", index, relocalise_before)
        self._apply(self.worker.due(index))
        self._follow_graph()

    def poll(self) -> None:
        """Loops that are in (live: as soon as they are)."""
        if self.worker.apply == "asap":
            self._apply(self.worker.due())
        self._follow_graph()

    def finish(self) -> None:
        """Every outstanding loop, waited for and applied (the end of the stream)."""
        self._apply(self.worker.drain())

    def close(self) -> None:
        self.worker.close()

    # --- gates -----------------------------------------------------------------------------
    def _apply(self, results) -> None:
        for res in results:
            for loop in res.value:
                self._judge(loop)

    def _judge(self, loop: VerifiedLoop) -> None:
        cfg = self.config
        m, q = loop.match, loop.query
        T_dev = self.T_dev_from_cam @ loop.T_match_from_query @ self._T_cam_from_dev
        cov = self._floored(self._Ad @ loop.covariance @ self._Ad.T)
        drift = cfg.drift_per_metre_depth if loop.method == "depth" else cfg.drift_per_metre
        predicted, chain = self._prediction(m, q, drift)
        S = cov + chain
        d = se3_log(invert_pose(predicted) @ T_dev)
        try:
            chi2 = float(d @ np.linalg.solve(S, d))
        except np.linalg.LinAlgError:
            chi2 = float("inf")
        dt, dr = relative_motion(predicted, T_dev)
        event = self._event(loop, chi2, dt, np.degrees(dr))
        why = ""
        if not chi2 <= cfg.gate_chi2:
            why = "chi-square"
        elif self.gravity_aligned and self._tilt_deg(m, T_dev, predicted) > cfg.max_tilt_deg:
            why = "tilt"
        if why:
            event["rejected"] = why
            self.state.rejected[why] = self.state.rejected.get(why, 0) + 1
            self.state.records.append(LoopRecord(event, False))
            self.worker.call("verdict", q, m, False)
            log.info("loop %d -> %d rejected by the %s gate (chi2 %.1f)", q, m, why, chi2)
            return
        self.graph.add_loop(m, q, T_dev, cov, kernel="cauchy", k=self._kernel_scale(d, cov))
        self.graph.optimise()
        self.state.records.append(LoopRecord(event, True))
        self._accepted += 1
        self._awaiting = max(self._awaiting or -1, self.graph.newest)
        log.info(
            "loop %d -> %d (%s, %d inliers): correction %.1f cm, %.2f deg",
            q, m, loop.method, loop.inliers, 100 * dt, np.degrees(dr),
        )  # fmt: skip

    def _kernel_scale(self, d: FloatArray, cov: FloatArray) -> float:
        """The Cauchy kernel's scale (sigmas of the whitened residual): the correction this
        loop asks for, measured in its own covariance, fits inside it. A true loop after
        drift sits many of its own sigmas from the graph (the chi-square gate judged that
        against the chain's covariance); at the default scale the kernel would weigh it down
        before the optimisation could follow it. A loop the optimisation still disagrees
        with after that is removed (:class:`~iloco.backend.pose_graph.PoseGraph`)."""
        try:
            own = float(np.sqrt(max(d @ np.linalg.solve(cov, d), 0.0)))
        except np.linalg.LinAlgError:
            own = 0.0
        return max(CAUCHY_K, self.config.kernel_margin * own)

    def _floored(self, cov: FloatArray) -> FloatArray:
        """The loop's covariance, no tighter than ``sigma_floor`` per axis."""
        sm, sdeg = self.config.sigma_floor
        floor = np.array([np.radians(sdeg) ** 2] * 3 + [sm**2] * 3)
        cov = 0.5 * (cov + cov.T)
        return cov + np.diag(np.maximum(floor - np.diag(cov), 0.0))

    def _prediction(
        self, m: int, q: int, drift_per_metre: tuple[float, float]
    ) -> tuple[FloatArray, FloatArray]:
        """The graph's ``T_m_from_q`` (device) and its covariance (the odometry chain's,
        widened by the drift allowance over the path between them)."""
        graph = self.graph
        s = graph.newest_solved(upto=q)
        if s is not None and s >= m:
            T_q = graph.pose(s) @ invert_pose(self._odometry_pose(s)) @ self._odometry_pose(q)
        else:
            T_q = self._odometry_pose(q)
        T_pred = invert_pose(graph.pose(m)) @ T_q
        P = np.zeros((6, 6))
        path = 0.0
        for k in range(m + 1, q + 1):
            step = invert_pose(self._odometry_pose(k - 1)) @ self._odometry_pose(k)
            path += float(np.linalg.norm(step[:3, 3]))
            cov = graph.odometry_cov.get(k)
            A = adjoint(invert_pose(step))
            P = A @ P @ A.T
            if cov is not None:
                P = P + cov
        a_m, a_deg = drift_per_metre
        drift = np.array([np.radians(a_deg * path) ** 2] * 3 + [(a_m * path) ** 2] * 3)
        return T_pred, P + np.diag(drift)

    def _tilt_deg(self, m: int, T_dev: FloatArray, predicted: FloatArray) -> float:
        """How far the loop would tilt keyframe ``q``'s up axis (deg), against the graph."""
        R_m = self.graph.pose(m)[:3, :3]
        up_loop = (R_m @ T_dev[:3, :3]).T @ np.array([0.0, 0.0, 1.0])
        up_pred = (R_m @ predicted[:3, :3]).T @ np.array([0.0, 0.0, 1.0])
        c = float(np.clip(up_loop @ up_pred, -1.0, 1.0))
        return float(np.degrees(np.arccos(c)))

    def _event(self, loop: VerifiedLoop, chi2: float, dt: float, ddeg: float) -> dict:
        q, m = self.store[loop.query], self.store[loop.match]
        # The first eight are what the report's loop table shows.
        return {
            "t_query": q.t,
            "query": int(loop.query),
            "match": int(loop.match),
            "method": loop.method,
            "inliers": int(loop.inliers),
            "correction_m": float(dt),
            "correction_deg": float(ddeg),
            "removed": False,
            "chi2": chi2,
            "t_match": m.t,
            "stamp_query": q.stamp,
            "stamp_match": m.stamp,
            "icp_overlap": round(float(loop.icp_overlap), 3),
            "found": dict(loop.info),
            "icp_rmse_m": float(loop.icp_rmse),
            "T_match_from_query": np.asarray(loop.T_match_from_query).round(6).tolist(),
        }

    # --- the graph moved -------------------------------------------------------------------
    def _follow_graph(self) -> None:
        """After a loop's solution is in: the online correction, the "graph moved" event,
        and loops the graph removed marked so."""
        graph = self.graph
        if self._awaiting is None or graph.solution_of < self._awaiting:
            return
        newest = graph.newest_solved()
        if newest is not None:
            self.T_map_from_odom = graph.pose(newest) @ invert_pose(self._odometry_pose(newest))
        self._awaiting = None
        self.store.graph_moved(GraphMoved(graph.solution_of, self._accepted, self._shift()))
        self._mark_removed(tell=True)

    def _shift(self) -> float:
        """The largest move of a keyframe's position since the last "graph moved"."""
        shift = 0.0
        for kf in self.store:
            p = self.store.pose(kf.index)[:3, 3]
            before = self._seen.get(kf.index, kf.T_world_from_cam_online[:3, 3])
            shift = max(shift, float(np.linalg.norm(p - before)))
            self._seen[kf.index] = p
        return shift

    def _mark_removed(self, tell: bool = False) -> None:
        """Loops the graph took out marked so (``tell``: and the closer told)."""
        removed = {(i, j): chi2 for i, j, chi2 in self.graph.removed_loops}
        for rec in self.state.records:
            key = (rec.event["match"], rec.event["query"])
            if rec.accepted and key in removed and not rec.event["removed"]:
                rec.event["removed"] = True
                rec.event["chi2_after"] = removed[key]
                if tell:
                    self.worker.call("verdict", key[1], key[0], False)

    @property
    def accepted_loops(self) -> list[dict]:
        """Every loop that went into the graph, in order (their ``run.json`` events)."""
        return [r.event for r in self.state.records if r.accepted]

    def report(self) -> dict:
        """``run.json``'s loop section."""
        self._mark_removed()
        events = [r.event for r in self.state.records if r.accepted]
        return {
            "events": events,
            "accepted": len(events),
            "removed": sum(bool(e["removed"]) for e in events),
            "rejected_by_gates": dict(self.state.rejected),
            "rejected": [r.event for r in self.state.records if not r.accepted],
            "graph_moved": len(self.store.moves),
            "graph_moved_max_shift_m": max((m.max_shift_m for m in self.store.moves), default=0.0),
            "keyframe_stamps": [kf.stamp for kf in self.store if kf.has_images],
            "closer": self.closer.report(),
        }
