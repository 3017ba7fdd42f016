"""Depth odometry: point-to-plane ICP on LiDAR depth maps, frame to keyframe.

**Alignment** (:func:`icp_align`, :func:`icp_align_pyramids`): the current frame's points are
moved by the estimate ``T_ref_from_cur``, projected into the reference depth map, and matched to
the reference point at that pixel (projective data association); each pair contributes the
point-to-plane residual ``n_ref . (T p_cur - q_ref)``. Pairs farther apart than a gate or with
disagreeing normals are dropped, the rest weighted by the LiDAR confidence and a robust kernel
(Huber or Tukey), and Gauss-Newton runs coarse to fine over a depth pyramid. The increment is a
right perturbation, ``T <- T Exp(delta)``, with ``delta = (omega, v)`` in the current camera's
frame: the same tangent GTSAM's ``Pose3`` uses, so the covariance goes to the back end as is.

**Degeneracy**: a single plane constrains only 3 of the 6 directions (in-plane translation and
rotation about the normal are free). The 6x6 normal matrix of the coarsest pyramid level (whose
normals are the least noisy) is made unit-free (rotation scaled by the mean depth, divided by
the total weight), and directions with an eigenvalue below ``degenerate_eigen`` are *not solved
for* at any level: there the estimate keeps its initial value (the caller's prediction)
instead of following noise, the result says ``degenerate=True``, and its covariance in those
directions is large (``degenerate_sigma``).

**Odometry** (:class:`DepthIcpOdometry`, ``mode = "icp"``): each processed frame is tracked
against the latest keyframe, starting from a constant-velocity prediction that is also a soft
prior (MAP of prior and depth, so weakly observed directions lean on the motion model); the
predicted velocity fades (``velocity_decay_s``) so that motion in unobservable directions does
not coast on for ever. A new keyframe is taken when the camera has moved or turned far enough
or the overlap drops. Frames closer in time than ``min_frame_interval`` to the last processed
one are skipped; the world frame is the first camera's. It uses :data:`ODOMETRY_ICP`: 2x2-binned
depth, which on dense 30-60 Hz streams is both faster and more accurate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose, project_to_so3, rotation_angle, se3_exp, se3_log
from iloco.odometry.base import KeyframeSnapshot, PoseEstimate, TrackingState
from iloco.odometry.lie_kernels import (
    compose_kernel,
    se3_exp_kernel,
    se3_log_kernel,
    solve_small_kernel,
)
from iloco.odometry.normals import (
    DepthPyramid,
    build_pyramid,
    jit_cached,
)
from iloco.odometry.settings import IcpConfig, IcpOdometryConfig
from iloco.pipeline.prefetch import PreparedFrames
from iloco.types import Event, Intrinsics, RgbdFrame, Trajectory

FloatArray = NDArray[np.float64]
# Fast maths that still honours NaN and inf (the maps hold NaN where there is no depth).
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def _jit(fn):
    """``numba.njit``, cached on disk when some cache location is writable; without the GIL
    (``nogil``), so that a worker thread's depth pyramid runs beside the tracking."""
    try:
        return numba.njit(cache=True, fastmath=_FASTMATH, nogil=True)(fn)
    except RuntimeError:  # no writable cache location (read-only install)
        return numba.njit(fastmath=_FASTMATH, nogil=True)(fn)


@dataclass(frozen=True, eq=False)
class IcpResult:
    """What one alignment found.

    ``T_ref_from_cur``: the pose of the current camera in the reference camera's frame.
    ``covariance``: 6x6, tangent ``(omega, v)`` of a right perturbation (GTSAM's ``Pose3``).
    ``inliers``: matched pairs at the finest level; ``rmse``: their point-to-plane residual (m).
    ``degenerate``: some direction was not observable (kept at the initial guess);
    ``degenerate_directions`` holds them as unit-free 6-vectors (rows). ``ok``: enough inliers.
    ``info``: eigenvalues, iterations, per-level counts.
    """

    T_ref_from_cur: FloatArray
    covariance: FloatArray
    inliers: int
    rmse: float
    degenerate: bool
    ok: bool
    degenerate_directions: FloatArray = field(default_factory=lambda: np.zeros((0, 6)))
    info: dict = field(default_factory=dict)


@_jit
def _accumulate(T, sV, sN, sW, stride, rV, rN, rW, fx, fy, cx, cy, max_d, cos_n, kernel, k):
    """Normal equations (H, b) of the point-to-plane pairs at the estimate T_ref_from_cur, and
    (number of pairs, sum of weights, sum of weighted squared residuals, sum of depths)."""
    H = np.zeros((6, 6))
    b = np.zeros(6)
    R00, R01, R02, t0 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    R10, R11, R12, t1 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    R20, R21, R22, t2 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    hs, ws = sW.shape
    hr, wr = rW.shape
    n = 0
    sum_w = 0.0
    sum_wr2 = 0.0
    sum_z = 0.0
    max_d2 = max_d * max_d
    J = np.empty(6)
    for v in range(0, hs, stride):
        for u in range(0, ws, stride):
            wc = sW[v, u]
            if wc <= 0.0:
                continue
            px, py, pz = sV[v, u, 0], sV[v, u, 1], sV[v, u, 2]
            qx = R00 * px + R01 * py + R02 * pz + t0
            qy = R10 * px + R11 * py + R12 * pz + t1
            qz = R20 * px + R21 * py + R22 * pz + t2
            if qz <= 1e-6:
                continue
            uf = fx * qx / qz + cx + 0.5
            vf = fy * qy / qz + cy + 0.5
            if uf < 0.0 or vf < 0.0 or uf >= wr or vf >= hr:
                continue
            ur = int(uf)
            vr = int(vf)
            wref = rW[vr, ur]
            if wref <= 0.0:
                continue
            dx = qx - rV[vr, ur, 0]
            dy = qy - rV[vr, ur, 1]
            dz = qz - rV[vr, ur, 2]
            if dx * dx + dy * dy + dz * dz > max_d2:
                continue
            nx, ny, nz = rN[vr, ur, 0], rN[vr, ur, 1], rN[vr, ur, 2]
            snx, sny, snz = sN[v, u, 0], sN[v, u, 1], sN[v, u, 2]
            mx = R00 * snx + R01 * sny + R02 * snz
            my = R10 * snx + R11 * sny + R12 * snz
            mz = R20 * snx + R21 * sny + R22 * snz
            if mx * nx + my * ny + mz * nz < cos_n:
                continue
            r = nx * dx + ny * dy + nz * dz
            a = abs(r)
            if kernel == 0:  # Huber
                rw = 1.0 if a <= k else k / a
            elif kernel == 1:  # Tukey
                if a >= k:
                    continue
                x = 1.0 - (r / k) * (r / k)
                rw = x * x
            else:
                rw = 1.0
            wt = wc * wref * rw
            # Right perturbation: d(T Exp(delta) p)/d(omega, v) dotted with n is
            # (p x m, m) with m = R^T n, the reference normal in the current frame.
            cnx = R00 * nx + R10 * ny + R20 * nz
            cny = R01 * nx + R11 * ny + R21 * nz
            cnz = R02 * nx + R12 * ny + R22 * nz
            J[0] = py * cnz - pz * cny
            J[1] = pz * cnx - px * cnz
            J[2] = px * cny - py * cnx
            J[3] = cnx
            J[4] = cny
            J[5] = cnz
            for i in range(6):
                wJi = wt * J[i]
                b[i] += wJi * r
                for j in range(i, 6):
                    H[i, j] += wJi * J[j]
            n += 1
            sum_w += wt
            sum_wr2 += wt * r * r
            sum_z += pz
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    return H, b, n, sum_w, sum_wr2, sum_z


@dataclass(frozen=True)
class _Conditioning:
    """The normal matrix made unit-free and split into observed and degenerate directions."""

    S: FloatArray  # diag scaling: xi = S xi'
    eigenvalues: FloatArray  # of S H S / sum_w, ascending
    vectors: FloatArray  # columns, unit-free
    good: NDArray[np.bool_]


@jit_cached
def _condition_kernel(H, sum_w, scale_m, threshold, s, eigenvalues, vectors, good):
    """Fills the scaling ``s`` (diagonal of S), the eigen-decomposition of ``S H S / sum_w``
    and the observed directions (``good``) in place."""
    for i in range(3):
        s[i] = 1.0 / scale_m
        s[3 + i] = 1.0
    Hs = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            Hs[i, j] = s[i] * H[i, j] * s[j] / max(sum_w, 1e-12)
    lam, V = np.linalg.eigh(Hs)
    cut = max(threshold, 1e-9)
    for i in range(6):
        eigenvalues[i] = lam[i]
        good[i] = lam[i] >= cut
        for j in range(6):
            vectors[i, j] = V[i, j]


@jit_cached
def _step_kernel(H, b, s, vectors, good, data_variance, has_prior, T_prior_inv, info, T):
    """Gauss-Newton step from the data in its observed directions, plus the prior.

    Degenerate directions get no data at all: there the prior (or, without one, the current
    estimate) decides. ``info`` is the prior's information, 6x6 on the right tangent at the
    prior pose (whose inverse is ``T_prior_inv``). All in the unit-free coordinates of the
    scaling ``s``: the projection ``P`` onto the observed directions, ``P S H S P``.
    """
    P = np.zeros((6, 6))
    m = 0
    for c in range(6):
        if good[c]:
            m += 1
            for i in range(6):
                for j in range(6):
                    P[i, j] += vectors[i, c] * vectors[j, c]
    PA = np.zeros((6, 6))  # P S H S
    for i in range(6):
        for k in range(6):
            for j in range(6):
                PA[i, j] += P[i, k] * s[k] * H[k, j] * s[j]
    Hs = np.zeros((6, 6))
    bs = np.zeros(6)
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += PA[i, k] * P[k, j]
            Hs[i, j] = acc / data_variance
            bs[i] += P[i, j] * s[j] * b[j] / data_variance
    step = np.zeros(6)
    if not has_prior:
        if m == 0:
            return step
        idx = np.empty(m, np.int64)
        c = 0
        for i in range(6):
            if good[i]:
                idx[c] = i
                c += 1
        A = np.zeros((m, m))
        r = np.zeros(m)
        for p in range(m):
            for q in range(m):
                for i in range(6):
                    for j in range(6):
                        A[p, q] += vectors[i, idx[p]] * Hs[i, j] * vectors[j, idx[q]]
            for i in range(6):
                r[p] += vectors[i, idx[p]] * bs[i]
        x = np.empty(m)
        if not solve_small_kernel(A, r, x):
            return step
        for i in range(6):
            acc = 0.0
            for p in range(m):
                acc += vectors[i, idx[p]] * x[p]
            step[i] = -s[i] * acc
    else:
        e = se3_log_kernel(compose_kernel(T_prior_inv, T))
        M = np.empty((6, 6))
        r = np.empty(6)
        for i in range(6):
            acc = bs[i]
            for j in range(6):
                lij = s[i] * info[i, j] * s[j]
                M[i, j] = Hs[i, j] + lij
                acc += lij * e[j] / s[j]
            r[i] = acc
        x = np.empty(6)
        if not solve_small_kernel(M, r, x):
            return step
        for i in range(6):
            step[i] = -s[i] * x[i]
    for i in range(6):
        if not np.isfinite(step[i]):
            return np.zeros(6)
    return step


@jit_cached
def _gauss_newton_level(
    T, sV, sN, sW, stride, rV, rN, rW, fx, fy, cx, cy, max_d, cos_n, kernel, robust_k,
    iterations, converged, has_prior, T_prior_inv, info, recondition, have_cond,
    threshold, inflation, s, eigenvalues, vectors, good,
):  # fmt: skip
    """One pyramid level of Gauss-Newton, in compiled code: each iteration associates,
    accumulates and steps ``T <- T Exp(delta)`` until the step is below ``converged``.

    The conditioning (``s``, ``eigenvalues``, ``vectors``, ``good``, updated in place) is
    taken afresh at every iteration of a ``recondition`` level (the coarsest) and at the
    first iteration anywhere when ``have_cond`` is false. Returns the estimate, the last
    iteration's normal equations and statistics, the iterations done and the scale (m).
    """
    H = np.zeros((6, 6))
    b = np.zeros(6)
    n = 0
    sum_w = sum_wr2 = sum_z = 0.0
    scale_m = -1.0
    done = 0
    for _ in range(iterations):
        H, b, n, sum_w, sum_wr2, sum_z = _accumulate(
            T, sV, sN, sW, stride, rV, rN, rW, fx, fy, cx, cy, max_d, cos_n, kernel, robust_k
        )
        done += 1
        if n < 12:
            break
        if recondition or not have_cond:
            # Degeneracy is judged at the coarsest level, where 2x2-binned depth gives
            # normals clean enough that one noisy wall does not look like a corner.
            scale_m = max(sum_z / n, 0.2)
            _condition_kernel(H, sum_w, scale_m, threshold, s, eigenvalues, vectors, good)
            have_cond = True
        variance = inflation * max(sum_wr2 / max(sum_w, 1e-12), 1e-8)
        delta = _step_kernel(H, b, s, vectors, good, variance, has_prior, T_prior_inv, info, T)
        T = compose_kernel(T, se3_exp_kernel(delta))
        small = True
        for i in range(6):
            if abs(delta[i]) >= converged:
                small = False
        if small:
            break
    return T, H, n, sum_w, sum_wr2, done, scale_m, have_cond


def _covariance(H: FloatArray, sigma2: float, c: _Conditioning, config: IcpConfig) -> FloatArray:
    """Inflated ``sigma^2 H^-1`` in the observed subspace of ``c``, ``degenerate_sigma^2`` in
    its degenerate directions (unit-free: metres, and metres at the median depth)."""
    Vg = c.vectors[:, c.good]
    Vd = c.vectors[:, ~c.good]
    cov_s = (config.degenerate_sigma**2) * (Vd @ Vd.T)
    if Vg.shape[1]:
        Hg = Vg.T @ (c.S @ H @ c.S) @ Vg
        lam, U = np.linalg.eigh(Hg)
        var = config.covariance_inflation * sigma2 / np.maximum(lam, 1e-300)
        var = np.minimum(var, config.degenerate_sigma**2)
        W = Vg @ U
        cov_s = cov_s + (W * var) @ W.T
    cov = c.S @ cov_s @ c.S
    return 0.5 * (cov + cov.T)


def _rigid(T: FloatArray) -> FloatArray:
    """``T`` with its rotation re-orthonormalised: chained products (and ``invert_pose``,
    which transposes) otherwise let round-off grow from frame to frame."""
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = project_to_so3(out[:3, :3])
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def association_settings(cfg: IcpConfig) -> tuple[int, float]:
    """The robust kernel's code for :func:`_accumulate` and the cosine of the largest normal
    angle a pair may have."""
    kernel = {"huber": 0, "tukey": 1, "none": 2}[cfg.robust]
    return kernel, float(np.cos(np.deg2rad(cfg.max_normal_angle_deg)))


def level_settings(cfg: IcpConfig, level: int) -> tuple[int, float, float]:
    """Pixel stride, pair distance bound (m) and robust scale (m) at pyramid ``level``
    (0 finest): a coarser level samples sparser pixels and starts further from the answer."""
    stride = max(1, cfg.stride >> level)
    max_d = cfg.max_distance * 2**level
    robust_k = cfg.robust_scale * (3.0 if cfg.robust == "tukey" else 1.0) * 2**level
    return stride, max_d, robust_k


def icp_align_pyramids(
    ref: DepthPyramid,
    cur: DepthPyramid,
    T_ref_from_cur_init: FloatArray,
    config: IcpConfig | None = None,
    prior_information: FloatArray | None = None,
) -> IcpResult:
    """Align two prepared depth pyramids (see :func:`iloco.odometry.normals.build_pyramid`).

    Starts at ``T_ref_from_cur_init`` (the caller's prediction) and keeps it in directions the
    geometry does not constrain. With ``prior_information`` (6x6, right tangent ``(omega, v)``
    at the initial guess) the initial guess is also a soft prior: the solution is the MAP of
    the prior and the depth data, whose information is ``H / (sigma^2 covariance_inflation)``.
    The returned covariance is the data's alone (no prior), for a back end to fuse.
    """
    cfg = config or IcpConfig()
    T = _rigid(T_ref_from_cur_init)
    has_prior = prior_information is not None
    T_prior_inv = invert_pose(T)
    info = np.asarray(prior_information, float) if has_prior else np.zeros((6, 6))
    kernel, cos_n = association_settings(cfg)
    levels = min(len(ref.levels), len(cur.levels), cfg.levels)
    per_level = []
    s, eigenvalues, vectors = np.ones(6), np.zeros(6), np.eye(6)
    good = np.zeros(6, np.bool_)
    have_cond = False
    H = np.zeros((6, 6))
    n = 0
    sum_w = sum_wr2 = 0.0
    scale_m = 1.0
    total_iters = 0
    for li in range(levels - 1, -1, -1):
        rl, cl = ref.levels[li], cur.levels[li]
        k = rl.intrinsics
        stride, max_d, robust_k = level_settings(cfg, li)
        T, H, n, sum_w, sum_wr2, done, level_scale, have_cond = _gauss_newton_level(
            T, cl.V, cl.N, cl.W, stride, rl.V, rl.N, rl.W,
            k.fx, k.fy, k.cx, k.cy, max_d, cos_n, kernel, robust_k,
            cfg.iterations[levels - 1 - li], cfg.converged, has_prior, T_prior_inv, info,
            li == levels - 1, have_cond, cfg.degenerate_eigen, cfg.covariance_inflation,
            s, eigenvalues, vectors, good,
        )  # fmt: skip
        if level_scale > 0.0:
            scale_m = level_scale
        total_iters += done
        per_level.append({"level": li, "iterations": done, "pairs": int(n)})
    cond = _Conditioning(np.diag(s), eigenvalues, vectors, good) if have_cond else None
    # The statistics are those of the finest level's last iteration (one step before the
    # final estimate, which has converged by then): a further pass would cost a third more.
    ok = n >= cfg.min_inliers
    if n >= 12 and cond is not None:
        sigma2 = sum_wr2 / max(sum_w, 1e-12)
        cov = _covariance(H, sigma2, cond, cfg)
        rmse = float(np.sqrt(sigma2))
        degenerate = bool(not cond.good.all())
        directions = cond.vectors[:, ~cond.good].T.copy()
        eig = cond.eigenvalues.tolist()
    else:
        cov = np.eye(6) * cfg.degenerate_sigma**2
        rmse = float("nan")
        degenerate = True
        directions = np.eye(6)
        eig = [0.0] * 6
    info = {
        "iterations": total_iters,
        "levels": per_level,
        "eigenvalues": eig,
        "scale_m": scale_m,
        "valid_points": int(np.count_nonzero(cur.finest.W > 0)),
    }
    return IcpResult(_rigid(T), cov, int(n), rmse, degenerate, bool(ok), directions, info)


def icp_align(
    ref_depth: NDArray[np.floating],
    ref_K: Intrinsics,
    cur_depth: NDArray[np.floating],
    cur_K: Intrinsics,
    T_ref_from_cur_init: FloatArray | None = None,
    ref_confidence: NDArray[np.uint8] | None = None,
    cur_confidence: NDArray[np.uint8] | None = None,
    config: IcpConfig | None = None,
) -> IcpResult:
    """Point-to-plane ICP of the depth map ``cur_depth`` onto ``ref_depth`` (metres, NaN none).

    Returns ``T_ref_from_cur`` (current camera in the reference camera frame) with its
    covariance and a degeneracy flag; see :class:`IcpResult`. ``T_ref_from_cur_init`` is the
    starting guess (identity if omitted) and is kept in directions the geometry leaves free.
    Both intrinsics describe their depth map's own resolution. For a sequence, build each
    pyramid once with :func:`build_pyramid` and call :func:`icp_align_pyramids`.
    """
    cfg = config or IcpConfig()
    init = np.eye(4) if T_ref_from_cur_init is None else np.asarray(T_ref_from_cur_init, float)
    ref = prepare(ref_depth, ref_K, ref_confidence, cfg)
    cur = prepare(cur_depth, cur_K, cur_confidence, cfg)
    return icp_align_pyramids(ref, cur, init, cfg)


def prepare(
    depth: NDArray[np.floating],
    intrinsics: Intrinsics,
    confidence: NDArray[np.uint8] | None,
    config: IcpConfig,
) -> DepthPyramid:
    """The pyramid :func:`icp_align_pyramids` takes, built with the config's depth settings."""
    return build_pyramid(
        depth,
        intrinsics,
        confidence,
        levels=config.levels,
        confidence_weights=config.confidence_weights,
        min_depth=config.min_depth,
        max_depth=config.max_depth,
        smooth_radius=config.smooth_radius,
        edge_radius=config.edge_radius,
        normal_radius=config.normal_radius,
        decimate=config.decimate,
    )


# --- odometry ---------------------------------------------------------------------------------


class DepthIcpOdometry:
    """Depth-only odometry (``mode = "icp"``): frame-to-keyframe point-to-plane ICP.

    Emits one :class:`PoseEstimate` per processed depth frame (IMU samples are ignored);
    ``T_ref_from_cam`` is the motion from the keyframe (``ref_t``). The world frame is the
    first camera's (``T_world_from_first``, identity by default): depth alone does not know
    gravity. ``info`` holds ``degenerate``, the ICP figures and the time spent (ms).
    """

    mode = "icp"

    def __init__(
        self,
        config: IcpOdometryConfig | None = None,
        T_world_from_first: FloatArray | None = None,
    ) -> None:
        self.config = config or IcpOdometryConfig()
        self._T0 = np.eye(4) if T_world_from_first is None else np.asarray(T_world_from_first)
        self._kf: tuple[float, DepthPyramid, FloatArray] | None = None  # t, pyramid, T_w_kf
        self._times: list[float] = []
        self._poses: list[FloatArray] = []
        self.estimates: list[PoseEstimate] = []
        self.counts = {"frames": 0, "processed": 0, "skipped": 0, "no_depth": 0}
        self.counts.update(lost=0, degenerate=0, keyframes=0)
        self._lost = False
        #: Depth pyramids built ahead by :meth:`prepare` (a worker thread).
        self._prepared: PreparedFrames[DepthPyramid] = PreparedFrames()

    #: :meth:`prepare` may run on several threads at once (it builds a pyramid, no state).
    parallel_prepare = True

    def prepare(self, frame: RgbdFrame) -> None:
        """HOOK (prefetch, :func:`iloco.pipeline.prefetched`): build ``frame``'s depth pyramid
        ahead, on a worker thread while the frame before is aligned (it depends on the frame
        and the configuration only: the estimates are the same with or without it)."""
        if frame.depth is not None:
            cfg = self.config.icp
            pyr = prepare(frame.depth, frame.depth_intrinsics, frame.confidence, cfg)
            self._prepared.put(frame, pyr)

    # The velocity (body twist per second) from the poses of the last ``velocity_window`` s.
    def _predict(self, t: float) -> FloatArray:
        T_last = self._poses[-1]
        if len(self._poses) < 2:
            return T_last
        t_last = self._times[-1]
        j = len(self._times) - 2
        while j > 0 and t_last - self._times[j] < self.config.velocity_window:
            j -= 1
        dt = t_last - self._times[j]
        if dt <= 0:
            return T_last
        twist = se3_log(invert_pose(self._poses[j]) @ T_last) / dt
        tau = self.config.velocity_decay_s
        if tau > 0:
            # Where the depth sees nothing (degenerate directions) the velocity is only ever
            # re-measured from earlier predictions: let it fade instead of coasting forever.
            twist = twist * np.exp(-(t - t_last) / tau)
        return T_last @ se3_exp(twist * (t - t_last))

    def _prior(self, t: float) -> FloatArray | None:
        """Information of the constant-velocity prediction of the pose at ``t``."""
        cfg = self.config
        if cfg.prior_speed_sigma <= 0 or cfg.prior_rate_sigma <= 0 or len(self._times) < 2:
            return None
        dt = max(t - self._times[-1], 1e-3)
        rot = (cfg.prior_rate_sigma * dt) ** -2
        trans = (cfg.prior_speed_sigma * dt) ** -2
        return np.diag([rot] * 3 + [trans] * 3)

    def process(self, event: Event) -> PoseEstimate | None:
        """Track a depth frame; other events (IMU, colour-only frames) give None."""
        if not isinstance(event, RgbdFrame):
            return None
        self.counts["frames"] += 1
        if event.depth is None:
            self.counts["no_depth"] += 1
            return None
        cfg = self.config
        if self._times and event.t - self._times[-1] < cfg.min_frame_interval - 1e-6:
            self.counts["skipped"] += 1
            return None
        start = time.perf_counter()
        pyr = self._prepared.take(event)
        if pyr is None:
            pyr = prepare(event.depth, event.depth_intrinsics, event.confidence, cfg.icp)
        self.counts["processed"] += 1
        if self._kf is None:
            self._kf = (event.t, pyr, self._T0.copy())
            self.counts["keyframes"] += 1
            return self._emit(
                PoseEstimate(
                    event.t, self._T0.copy(), TrackingState.INITIALISING, keyframe=True,
                    info={"time_ms": 1e3 * (time.perf_counter() - start)},
                    snapshot=_snapshot(event, self._T0),
                )
            )  # fmt: skip
        kf_t, kf_pyr, T_w_kf = self._kf
        T_pred = self._predict(event.t)
        init = _rigid(invert_pose(T_w_kf) @ T_pred)
        res = icp_align_pyramids(kf_pyr, pyr, init, cfg.icp, self._prior(event.t))
        corr = invert_pose(init) @ res.T_ref_from_cur
        corr_m = float(np.linalg.norm(corr[:3, 3]))
        corr_deg = float(np.rad2deg(rotation_angle(corr[:3, :3])))
        plausible = corr_m <= cfg.max_correction_m and corr_deg <= cfg.max_correction_deg
        info = {
            "method": "icp point-to-plane, frame to keyframe",
            "degenerate": res.degenerate,
            "rmse": res.rmse,
            "correction_m": corr_m,
            "correction_deg": corr_deg,
            **res.info,
        }
        if res.ok and plausible:
            state = TrackingState.RECOVERED if self._lost else TrackingState.OK
            self._lost = False
            T_kf_cur = res.T_ref_from_cur
            cov = res.covariance
            if res.degenerate:
                self.counts["degenerate"] += 1
        else:
            state = TrackingState.LOST
            self._lost = True
            self.counts["lost"] += 1
            info["why"] = "too few inliers" if not res.ok else "implausible correction"
            T_kf_cur = init
            cov = np.eye(6) * cfg.icp.degenerate_sigma**2
        T_w_cur = _rigid(T_w_kf @ T_kf_cur)
        overlap = res.inliers / max(res.info["valid_points"], 1) * cfg.icp.stride**2
        # A frame with too little depth of its own never becomes the keyframe (the next
        # frames would have nothing to track against); a failed one with depth does, so that
        # tracking starts again from the prediction.
        has_depth = res.info["valid_points"] >= cfg.icp.min_inliers * cfg.icp.stride**2
        new_kf = has_depth and (
            state != TrackingState.OK
            or np.linalg.norm(T_kf_cur[:3, 3]) > cfg.keyframe_distance
            or np.rad2deg(rotation_angle(T_kf_cur[:3, :3])) > cfg.keyframe_angle_deg
            or overlap < cfg.keyframe_overlap
        )
        if new_kf:
            self._kf = (event.t, pyr, T_w_cur)
            self.counts["keyframes"] += 1
        info["overlap"] = overlap
        info["time_ms"] = 1e3 * (time.perf_counter() - start)
        return self._emit(
            PoseEstimate(
                event.t, T_w_cur, state, ref_t=kf_t, T_ref_from_cam=T_kf_cur, covariance=cov,
                inliers=res.inliers, keyframe=new_kf, info=info,
                snapshot=_snapshot(event, T_w_cur) if new_kf else None,
            )
        )  # fmt: skip

    def _emit(self, est: PoseEstimate) -> PoseEstimate:
        self._times.append(est.t)
        self._poses.append(est.T_world_from_cam)
        self.estimates.append(est)
        return est

    def trajectory(self) -> Trajectory:
        """The camera poses of every processed frame (world: the first camera)."""
        poses = np.array(self._poses) if self._poses else np.zeros((0, 4, 4))
        meta = {
            "mode": self.mode,
            "world_frame": "first camera (OpenCV axes); depth alone does not know gravity",
            "counts": dict(self.counts),
        }
        return Trajectory(np.array(self._times), poses, meta)


def _snapshot(frame: RgbdFrame, T_world: FloatArray) -> KeyframeSnapshot:
    """A new keyframe as the ICP front end hands it out: stamp, pose (a copy) and frame; no
    features (depth ICP has none), so no working-picture intrinsics either."""
    return KeyframeSnapshot(frame.t, np.array(T_world, dtype=float, copy=True), frame)
