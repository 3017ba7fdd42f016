"""The camera-IMU time offset, from how the camera turns and how the gyro says it turns.

The iLoco app stamps video when it sends it, tens of milliseconds after capture, and the IMU
when its timer fires; no calibration tells by how much. Once the frame stamps are moved back
by the right offset ``d``::

    capture time on the IMU clock = frame stamp - d

the front end's rotation between two frames and the gyro's integral over the same interval
agree. :class:`TimeOffsetTracker` scores every ``d`` on a fine grid (1 ms by default) by the
squared difference of the two, summed over frame pairs, and refines the best grid point with a
parabola.

Three choices make it accurate from a few seconds of motion, not only over a whole session:

- **Rotations, not rates.** The app's video stamps jitter by ~4 ms from frame to frame;
  dividing a frame-to-frame rotation by a jittery stamp difference turns that jitter into
  rate errors of 10-50 % at every turn (a first-window estimate 11 ms low on the simulator's
  room-loop). The rotation over a pair of frames compared with the gyro's integral over the
  same (shifted) stamps only carries the jitter as a small endpoint error.
- **Pairs ``baseline_s`` apart** (0.1 s): the rotation grows with the baseline while the
  endpoint errors do not.
- **Vectors, when the camera-IMU rotation is known** (the iPhone's is, from the spec): the
  three components, signs included, pin ``d`` far better than the magnitude; a constant gyro
  bias is solved for in closed form at every ``d``. Without the rotation the magnitudes are
  compared (no extrinsics needed).

The sums per candidate offset are all it keeps, so each frame costs the same after an hour
as after a second, and the estimate can be asked for at any time: its ``sigma_s`` (from the
cost's curvature and the residual scatter) says when it is good enough to use.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import so3_log

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TimeOffsetEstimate:
    """``offset_s``: frame stamp minus capture time on the IMU clock; ``sigma_s``: its
    standard error; ``score``: the share of the visual rotation the gyro explains at the
    best offset (1 = all of it); ``ok``: trustworthy (enough motion, a clear minimum inside
    the search range, ``sigma_s`` small enough)."""

    offset_s: float
    score: float
    ok: bool
    pairs: int
    rate_std: float
    reason: str = ""
    sigma_s: float = float("nan")

    def as_dict(self) -> dict:
        return {
            "offset_s": self.offset_s,
            "sigma_s": self.sigma_s,
            "score": self.score,
            "ok": self.ok,
            "pairs": self.pairs,
            "rate_std_rad_s": self.rate_std,
            "reason": self.reason,
        }


def gyro_integral(imu_t: ArrayLike, gyro: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Knots and the cumulative integral ``G(t) = int w dt`` (piecewise linear) of the gyro.

    A sample holds the mean rate until the next one (the IMU interval convention).
    """
    t = np.asarray(imu_t, dtype=float)
    w = np.asarray(gyro, dtype=float)
    dt = np.diff(t)
    G = np.vstack([np.zeros((1, 3)), np.cumsum(w[:-1] * dt[:, None], axis=0)])
    return t, G


def _interp3(t: FloatArray, G: FloatArray, q: FloatArray) -> FloatArray:
    return np.stack([np.interp(q, t, G[:, k]) for k in range(3)], axis=-1)


class TimeOffsetTracker:
    """The camera-IMU time offset, estimated online; O(1) time and memory per sample.

    ``R_cam_from_dev``: the camera-IMU rotation (vector comparison and a gyro bias solved
    for), or None (rotation magnitudes only). ``search``: the offsets tried (s);
    ``baseline_s``: how far apart the frames of a pair are; ``max_sigma_s``: an estimate is
    ``ok`` only when its standard error is below this.
    """

    def __init__(
        self,
        R_cam_from_dev: ArrayLike | None = None,
        search: tuple[float, float] = (-0.1, 0.3),
        step: float = 1e-3,
        baseline_s: float = 0.1,
        max_sigma_s: float = 1.5e-3,
        min_pairs: int = 30,
        min_rate_std: float = 0.05,
        min_score: float = 0.5,
    ) -> None:
        if not search[1] > search[0] or not step > 0:
            raise ValueError(f"bad search range {search} or step {step}")
        self.R = None if R_cam_from_dev is None else np.asarray(R_cam_from_dev, float)
        self.offsets = np.arange(search[0], search[1] + 0.5 * step, step)
        self.step = float(step)
        self.baseline_s = float(baseline_s)
        self.max_sigma_s = float(max_sigma_s)
        self.min_pairs = int(min_pairs)
        self.min_rate_std = float(min_rate_std)
        self.min_score = float(min_score)
        # The gyro's integral over the last few seconds (enough for every pending pair).
        self._keep_s = 2.0 + (search[1] - search[0]) + 2.0 * self.baseline_s
        self._imu_t: list[float] = []
        self._imu_G: list[FloatArray] = []
        self._G = np.zeros(3)
        self._last_w: FloatArray | None = None
        self._frames: deque[tuple[float, FloatArray, bool]] = deque()
        self._pending: deque[tuple[float, float, FloatArray]] = deque()
        # Sums per candidate offset: residual energy, residual x dt (the bias), and the
        # constants: dt^2, visual rotation energy, pairs, and the visual rates' moments.
        n = len(self.offsets)
        self._S_rr = np.zeros(n)
        self._S_r = np.zeros((n, 3))
        self._S_tt = 0.0
        self._S_pp = 0.0
        self._count = 0
        self._span = 0.0  # frames per pair, summed (pairs overlap: their errors correlate)
        self._rate = np.zeros(2)

    @property
    def pairs(self) -> int:
        return self._count

    # --- input ---------------------------------------------------------------------------
    def add_imu(self, t: float, gyro: ArrayLike) -> None:
        """One gyro sample (rad/s) at ``t`` on the IMU clock; repeats and older ones are
        ignored."""
        t = float(t)
        if self._imu_t and t <= self._imu_t[-1]:
            return
        if self._last_w is not None:
            self._G = self._G + self._last_w * (t - self._imu_t[-1])
        self._imu_t.append(t)
        self._imu_G.append(self._G)
        self._last_w = np.asarray(gyro, dtype=float).copy()
        if t - self._imu_t[0] > 2.0 * self._keep_s:  # trim now and then, not every sample
            k = bisect.bisect_left(self._imu_t, t - self._keep_s)
            del self._imu_t[:k]
            del self._imu_G[:k]
        # Pairs are scored when frames come (or an estimate is asked for), not here: an IMU
        # sample must stay cheap, it makes the live pose.

    def add_frame(self, stamp: float, R_world_from_cam: ArrayLike, tracked: bool = True) -> None:
        """One frame's stamp and the front end's rotation there (``tracked``: measured)."""
        stamp = float(stamp)
        R = np.asarray(R_world_from_cam, dtype=float)[:3, :3]
        if tracked:
            partner = None
            for s, Rs, ok in reversed(self._frames):
                if stamp - s >= 0.9 * self.baseline_s:
                    partner = (s, Rs) if ok else None
                    break
            if partner is not None and stamp - partner[0] < 3.0 * self.baseline_s:
                span = sum(1 for s, _, _ in self._frames if s >= partner[0])
                phi = so3_log(partner[1].T @ R)
                self._pending.append((partner[0], stamp, phi))
                self._span += span
        self._frames.append((stamp, R, bool(tracked)))
        while self._frames and self._frames[0][0] < stamp - 3.0 * self.baseline_s:
            self._frames.popleft()
        self._drain()

    # --- output --------------------------------------------------------------------------
    def estimate(self, max_sigma_s: float | None = None) -> TimeOffsetEstimate:
        """The best offset so far, with its standard error and whether it can be trusted
        (``max_sigma_s``: another bound on the standard error than the tracker's)."""
        self._drain()
        n = self._count
        if n == 0:
            return TimeOffsetEstimate(0.0, 0.0, False, 0, 0.0, "too little data")
        mean_rate = self._rate[0] / n
        rate_std = float(np.sqrt(max(self._rate[1] / n - mean_rate**2, 0.0)))
        cost = self._cost()
        k = int(np.argmin(cost))
        best = float(self.offsets[k])
        curvature = 0.0
        if 0 < k < len(cost) - 1:
            s0, s1, s2 = cost[k - 1], cost[k], cost[k + 1]
            denom = s0 - 2 * s1 + s2
            if denom > 0:
                best += self.step * float(np.clip(0.5 * (s0 - s2) / denom, -0.5, 0.5))
                curvature = denom / self.step**2
        dims = 1 if self.R is None else 3
        dof = max(dims * n - (0 if self.R is None else 3) - 1, 1)
        var_r = max(float(cost[k]), 0.0) / dof
        overlap = 1.0
        sigma = float(np.sqrt(2.0 * var_r * overlap / curvature)) if curvature > 0 else np.inf
        score = float(1.0 - cost[k] / self._S_pp) if self._S_pp > 0 else 0.0
        reason = ""
        if n < self.min_pairs:
            reason = "too little data"
        elif rate_std < self.min_rate_std:
            reason = f"too little rotation (rate std {rate_std:.3f} rad/s)"
        elif k in (0, len(cost) - 1):
            reason = "minimum at the edge of the search range"
        elif score < self.min_score:
            reason = f"the gyro explains little of the rotation ({score:.2f})"
        elif not sigma <= (self.max_sigma_s if max_sigma_s is None else max_sigma_s):
            reason = f"uncertain (sigma {1e3 * sigma:.1f} ms)"
        return TimeOffsetEstimate(best, score, not reason, n, rate_std, reason, sigma)

    def bias_cam(self) -> FloatArray:
        """The gyro bias (camera frame, rad/s) fitted at the best offset (vector mode)."""
        if self._S_tt <= 0:
            return np.zeros(3)
        return self._S_r[int(np.argmin(self._cost()))] / self._S_tt

    # --- internals -----------------------------------------------------------------------
    def _cost(self) -> FloatArray:
        if self.R is None or self._S_tt <= 0:
            return self._S_rr.copy()
        return self._S_rr - np.einsum("ij,ij->i", self._S_r, self._S_r) / self._S_tt

    def _drain(self) -> None:
        """Score the pairs the IMU now covers at every candidate offset."""
        if not self._imu_t:
            return
        t_end = self._imu_t[-1]
        while self._pending and self._pending[0][1] - self.offsets[0] <= t_end:
            a, b, phi = self._pending.popleft()
            if a - self.offsets[-1] < self._imu_t[0]:
                continue  # before the IMU started
            self._accumulate(a, b, phi)

    def _accumulate(self, a: float, b: float, phi: FloatArray) -> None:
        lo = bisect.bisect_left(self._imu_t, a - self.offsets[-1]) - 1
        hi = bisect.bisect_right(self._imu_t, b - self.offsets[0]) + 1
        t = np.asarray(self._imu_t[max(lo, 0) : hi])
        G = np.asarray(self._imu_G[max(lo, 0) : hi])
        delta = _interp3(t, G, b - self.offsets) - _interp3(t, G, a - self.offsets)
        dt = b - a
        if self.R is None:
            r = np.linalg.norm(delta, axis=1) - np.linalg.norm(phi)
            self._S_rr += r * r
        else:
            r = delta @ self.R.T - phi
            self._S_rr += np.einsum("ij,ij->i", r, r)
            self._S_r += r * dt
            self._S_tt += dt * dt
        self._S_pp += float(phi @ phi)
        rate = float(np.linalg.norm(phi)) / dt
        self._rate += (rate, rate * rate)
        self._count += 1


def estimate_time_offset(
    frame_t: ArrayLike,
    R_world_from_cam: ArrayLike,
    imu_t: ArrayLike,
    gyro: ArrayLike,
    valid: ArrayLike | None = None,
    search: tuple[float, float] = (-0.1, 0.3),
    step: float = 1e-3,
    gyro_bias: ArrayLike = (0.0, 0.0, 0.0),
    R_cam_from_dev: ArrayLike | None = None,
    **options,
) -> TimeOffsetEstimate:
    """The offset ``d`` (s) over a whole recording: :class:`TimeOffsetTracker` fed at once.

    ``frame_t`` are the frame stamps, ``R_world_from_cam`` the front end's rotations there,
    ``valid`` which of them were tracked; ``imu_t``/``gyro`` the IMU samples (rad/s).
    """
    tracker = TimeOffsetTracker(R_cam_from_dev, search=search, step=step, **options)
    w = np.asarray(gyro, float) - np.asarray(gyro_bias, float)
    ft = np.asarray(frame_t, float)
    ok = np.ones(len(ft), bool) if valid is None else np.asarray(valid, bool)
    R = np.asarray(R_world_from_cam, float)
    it = np.asarray(imu_t, float)
    # In time order, as they would arrive: the tracker keeps only the recent IMU.
    order = np.argsort(np.concatenate([it, ft]), kind="stable")
    for k in order:
        if k < len(it):
            tracker.add_imu(it[k], w[k])
        else:
            j = k - len(it)
            tracker.add_frame(ft[j], R[j], bool(ok[j]))
    return tracker.estimate()


def grid_period(
    stamps: ArrayLike, rel_search: float = 0.15, steps: int = 601, min_resultant: float = 0.35
):
    """(period, phase) of the regular grid that jittered stamps come from, or None.

    Each candidate period (around the median difference) wraps the stamps onto a circle; the
    grid's is where they bunch most (the largest mean resultant), whatever the jitter (up to
    about half a period either way). ``phase``: the grid's offset from the first stamp, in
    ``(-period / 2, period / 2]``. None when even the best candidate's stamps do not bunch
    (resultant below ``min_resultant``; 60 stamps at random phases give ~0.13, the
    simulator's 20-40 ms send delays on a 30 Hz grid 0.5): when many frames are missing
    (a live session dropping half of them while it is behind) the median difference is not
    near the camera's period, and a grid fitted there would move stamps by up to half of it.
    """
    st = np.asarray(stamps, dtype=float)
    if st.ndim != 1 or st.size < 3:
        return None
    d = np.diff(st)
    p0 = float(np.median(d))
    if not p0 > 0:
        return None
    x = st - st[0]
    periods = p0 * np.linspace(1.0 - rel_search, 1.0 + rel_search, steps)
    z = np.exp(2j * np.pi * x[None, :] / periods[:, None]).mean(axis=1)
    k = int(np.argmax(np.abs(z)))
    if abs(z[k]) < min_resultant:
        return None
    period = float(periods[k])
    phase = float(np.angle(z[k]) / (2 * np.pi) * period)
    return period, phase


class FrameClock:
    """Capture times of a steady camera from stamps that jitter: the stamps' regular grid.

    The app stamps video when it sends it: capture + a delay that varies from frame to frame
    (the simulator's: 20-40 ms, SD 4 ms). The camera captures on a steady period, so the
    stamps lie on a line ``phase + n * period`` (``n``: the frame's slot, gaps for dropped
    frames) plus that jitter; the line, fitted by least squares with exponential forgetting
    (``memory`` frames, so a slowly drifting clock is followed), gives each frame's stamp
    without its jitter (the mean delay stays: the time offset takes it out). At 1 rad/s a
    4 ms error is 0.23 deg of attitude and 4 mm of position at 1 m/s, which the IMU,
    integrated to the jittered stamp, would otherwise fight.

    Causal: a frame's time uses the stamps up to it. The first ``warmup`` frames, and any
    frame more than ``max_jump`` periods off the line (a new clock, a stall), pass through
    unchanged; ``max_jump`` such frames in a row restart the fit.
    """

    def __init__(self, memory: float = 300.0, warmup: int = 60, max_jump: float = 0.45) -> None:
        if not memory > 1 or warmup < 3 or not 0 < max_jump < 0.5:
            raise ValueError(f"bad FrameClock settings: {memory}, {warmup}, {max_jump}")
        self.forget = 1.0 - 1.0 / float(memory)
        self.warmup = int(warmup)
        self.max_jump = float(max_jump)
        self.reset()

    def reset(self) -> None:
        self._stamps: list[float] = []  # the warm-up's
        self._sums = np.zeros(5)  # w, w n, w n^2, w s, w n s (s relative to _s0)
        self._s0 = 0.0
        self._n = 0
        self._period = 0.0
        self._off = 0  # consecutive frames off the line
        self.restarts = 0

    @property
    def period(self) -> float | None:
        """The fitted frame period (s), once known."""
        return self._period if self._period > 0 else None

    def _fit(self) -> tuple[float, float]:
        w, wn, wnn, ws, wns = self._sums
        det = w * wnn - wn * wn
        period = (w * wns - wn * ws) / det
        phase = (ws - period * wn) / w
        return phase, period

    def _add(self, n: int, s: float) -> None:
        self._sums *= self.forget
        self._sums += (1.0, n, n * n, s - self._s0, n * (s - self._s0))

    def on_grid(self, stamp: float) -> float:
        """An earlier stamp put on the current grid (its nearest slot), without updating it;
        the stamp itself while there is no grid or it is too far off the line."""
        if self._period <= 0:
            return float(stamp)
        phase, period = self._fit()
        rel = float(stamp) - self._s0 - phase
        n = round(rel / period)
        if abs(rel - n * period) > self.max_jump * period:
            return float(stamp)
        return self._s0 + phase + n * period

    def capture(self, stamp: float) -> float:
        """This frame's stamp on the grid (or as it came, while the grid is not known)."""
        s = float(stamp)
        if self._period <= 0:
            self._stamps.append(s)
            if len(self._stamps) < self.warmup:
                return s
            st = np.asarray(self._stamps)
            found = grid_period(st)
            if found is None:
                self._stamps = self._stamps[-1:]
                return s
            period, phase = found
            self._s0 = float(st[0])
            slots = np.round((st - self._s0 - phase) / period).astype(int)
            A = np.column_stack([np.ones_like(st), slots])
            (phase, period), *_ = np.linalg.lstsq(A, st - self._s0, rcond=None)
            slots -= slots[0]
            for n, x in zip(slots, st, strict=True):
                self._add(int(n), float(x))
            self._n = int(slots[-1])
            self._stamps = []
            phase, self._period = self._fit()
            return self._s0 + phase + self._n * self._period
        phase, period = self._fit()
        rel = s - self._s0 - phase
        n = max(int(np.round(rel / period)), self._n + 1)
        if abs(rel - n * period) > self.max_jump * period:
            self._off += 1
            if self._off >= 3:  # not jitter: a new clock or a stall; start again
                self.reset()
                self.restarts += 1
                self._stamps = [s]
            return s
        self._off = 0
        self._add(n, s)
        self._n = n
        self._period = period
        phase, period = self._fit()
        return self._s0 + phase + n * period
