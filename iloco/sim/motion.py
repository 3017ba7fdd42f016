"""Continuous-time handheld walking motion of a phone, for the simulator.

A person walks along a path of 2-D waypoints (world floor plane, z up, metres) holding an
iPhone upright in portrait in front of them, screen toward their face, back camera facing
forward. :class:`Motion` gives the camera and device (IMU) pose, velocity, angular velocity
and acceleration at any time ``t`` (vectorised), which the renderer needs for sub-exposure
motion blur and :mod:`iloco.sim.imu` for interval-consistent IMU samples.

Frames (see ``shared/spec/iphone-stream-v1.md`` and :mod:`iloco.geometry`):

* Walker body frame B (internal): x forward, y left, z up. ``R_world_from_B = Rz(yaw) @
  Ry(-pitch) @ Rx(roll)``: yaw about world up (counter-clockwise positive), pitch positive
  when looking up, roll right-handed about the forward axis.
* Camera (OpenCV, native landscape picture): with the phone upright in portrait the camera's
  x axis points **down** (toward the phone's bottom edge), y points **left** and z forward.
  The phone's top edge is on the left of the picture; the floor is on the right.
* Device (CoreMotion): x right of the screen, y toward the top edge (world up when upright),
  z out of the screen, toward the walker (i.e. backward). ``T_world_from_dev =
  T_world_from_cam @ T_cam_from_dev`` with ``R_cam_from_dev = geometry.R_CAM_FROM_DEV`` and a
  lever arm: the IMU sits ``lever_arm`` metres from the camera toward the phone's bottom edge
  (``+x`` of the camera, ``-y`` of the device), 1 cm by default.

Smoothness: the speed along the path is built from degree-7 smoothsteps (C3), turns are
clothoid-like with curvature a smooth bump in arc length (C2), so positions are C4 and
orientations C3: acceleration and angular velocity are continuous, and so are their first
derivatives. Velocities, accelerations and angular velocities are taken by 4th-order central
differences of the closed-form pose (step 1 ms, error ~1e-9), which is simpler than carrying
every derivative by hand and far below any sensor noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from iloco.geometry import R_CAM_FROM_DEV, make_pose
from iloco.types import Trajectory

FloatArray = NDArray[np.float64]

#: Peak of the derivative of the degree-7 smoothstep (at u = 1/2).
_SMAX = 35.0 / 16.0
#: Camera axes in the walker body frame: x_cam = down, y_cam = left, z_cam = forward.
R_BODY_FROM_CAM = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
#: Step (s) of the central differences.
_H = 1e-3
_GL_X, _GL_W = np.polynomial.legendre.leggauss(24)


def _smoothstep(u: FloatArray) -> FloatArray:
    """Degree-7 smoothstep 0 -> 1 on [0, 1]; first three derivatives vanish at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u**4 * (35.0 - 84.0 * u + 70.0 * u**2 - 20.0 * u**3)


def _smoothstep_integral(u: FloatArray) -> FloatArray:
    """Integral of :func:`_smoothstep` from 0 to u (for u in [0, 1]); 1/2 at u = 1."""
    return u**5 * (7.0 - 14.0 * u + 10.0 * u**2 - 2.5 * u**3)


def room_loop_waypoints(
    size: tuple[float, float] = (6.0, 5.0),
    origin: tuple[float, float] = (0.0, 0.0),
    inset: float = 1.0,
    clockwise: bool = False,
) -> FloatArray:
    """Corners (4, 2) of a closed walk ``inset`` metres inside a rectangular room.

    The room spans ``[ox, ox + sx] x [oy, oy + sy]`` (``origin`` is its minimum corner, as in
    :mod:`iloco.sim.scene`); the loop starts on the side nearest ``y = oy`` and runs
    counter-clockwise (left turns) unless ``clockwise``.
    """
    (sx, sy), (ox, oy) = size, origin
    if inset <= 0 or 2 * inset >= min(sx, sy):
        raise ValueError(f"inset {inset} m does not fit a {sx} x {sy} m room")
    x0, x1, y0, y1 = ox + inset, ox + sx - inset, oy + inset, oy + sy - inset
    pts = np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
    return pts[::-1].copy() if clockwise else pts


@dataclass(frozen=True)
class WalkStyle:
    """How the person walks and holds the phone. Angles in radians, lengths in metres."""

    speed: float = 0.7  #: walking speed on straights (m/s)
    turn_speed: float = 0.5  #: speed through corners (m/s)
    max_accel: float = 0.8  #: peak along-path acceleration of speed changes (m/s^2)
    height: float = 1.4  #: mean camera height above the floor
    bob_amplitude: float = 0.02  #: vertical head bob at full walking speed
    bob_frequency: float = 2.0  #: step frequency (Hz); the seed varies it by +-5 %
    sway_amplitude: float = 0.01  #: lateral sway, at half the step frequency
    roll_wobble: float = math.radians(1.5)  #: at half the step frequency
    pitch_wobble: float = math.radians(0.8)  #: at the step frequency
    yaw_wobble: float = math.radians(1.0)  #: at half the step frequency
    pitch: float = math.radians(-5.0)  #: mean pitch (looking slightly down)
    look_yaw: float = math.radians(6.0)  #: slow look-around, a function of distance walked
    look_pitch: float = math.radians(4.0)
    look_wavelengths: tuple[float, float] = (4.0, 10.0)  #: range of look-around wavelengths
    pan_yaw: float = math.radians(35.0)  #: panning while paused at a corner
    pan_pitch: float = math.radians(5.0)
    stop_distance: float = 0.3  #: a pause before a corner ends this far before the turn


@dataclass(frozen=True)
class _Element:
    kind: str  # "straight" or "turn"
    s0: float
    length: float
    p0: tuple[float, float]
    th0: float
    dth: float = 0.0

    @property
    def s1(self) -> float:
        return self.s0 + self.length


def _turn_displacement(dth: float, length: float, frac: FloatArray) -> FloatArray:
    """Displacement (N, 2) along a turn from its start to ``frac * length``, heading 0 at start.

    The heading within the turn is ``dth * smoothstep(s / length)``; Gauss-Legendre with 24
    nodes integrates ``(cos, sin)`` of it to round-off.
    """
    frac = np.asarray(frac, dtype=float)
    x = 0.5 * (_GL_X[None, :] + 1.0) * frac[:, None]  # node positions in [0, frac]
    th = dth * _smoothstep(x)
    w = 0.5 * _GL_W[None, :] * frac[:, None] * length
    return np.stack([(w * np.cos(th)).sum(1), (w * np.sin(th)).sum(1)], axis=1)


class WalkPath:
    """A smooth planar curve by arc length through 2-D waypoints.

    Straight along each waypoint segment, with a clothoid-like turn at each corner whose
    curvature is a smooth bump: the heading turns by the corner's angle over ``turn_length``
    metres as a degree-7 smoothstep, so the curve's curvature (and a walker's yaw rate) is
    continuous. The straights lie exactly on the waypoint segments; the turns cut the corners.
    A closed path starts (s = 0) in the middle of the straight part of its first segment and
    is periodic in s with period :attr:`lap_length`.
    """

    def __init__(
        self, waypoints: ArrayLike, closed: bool, turn_rate_length: float, min_turn: float = 1e-3
    ) -> None:
        """``turn_rate_length`` = (speed through corners) / (peak yaw rate): seconds * m/s.

        A corner of angle ``d`` gets the length ``turn_rate_length * |d| * 35/16``, so that
        its peak heading rate at the corner speed is the requested one; corners too close
        together are shortened (turning faster) to fit.
        """
        pts = np.asarray(waypoints, dtype=float)[:, :2]
        # Drop repeated and collinear points.
        keep = [pts[0]]
        for p in pts[1:]:
            if np.linalg.norm(p - keep[-1]) > 1e-9:
                keep.append(p)
        if closed and len(keep) > 1 and np.linalg.norm(keep[0] - keep[-1]) < 1e-9:
            keep.pop()
        pts = np.array(keep)
        changed = True
        while changed and len(pts) > 2:
            changed = False
            n = len(pts)
            idx = range(n) if closed else range(1, n - 1)
            for i in idx:
                d_in = pts[i] - pts[i - 1]
                d_out = pts[(i + 1) % n] - pts[i]
                ang = math.atan2(d_in[0] * d_out[1] - d_in[1] * d_out[0], d_in @ d_out)
                if abs(ang) < min_turn:
                    pts = np.delete(pts, i, axis=0)
                    changed = True
                    break
        if len(pts) < (3 if closed else 2):
            raise ValueError("a path needs at least 2 distinct waypoints (3 when closed)")
        self.waypoints = pts
        self.closed = closed
        n = len(pts)
        n_seg = n if closed else n - 1
        seg = np.array([pts[(i + 1) % n] - pts[i] for i in range(n_seg)])
        seg_len = np.linalg.norm(seg, axis=1)
        seg_dir = seg / seg_len[:, None]
        seg_th = np.arctan2(seg_dir[:, 1], seg_dir[:, 0])
        # Corners: at vertex i between segment i-1 and segment i.
        corners = list(range(n)) if closed else list(range(1, n - 1))
        dth = {
            i: float(np.angle(np.exp(1j * (seg_th[i % n_seg] - seg_th[i - 1])))) for i in corners
        }
        for i, d in dth.items():
            if abs(d) > math.radians(170.0):
                raise ValueError(f"corner {i} turns by {math.degrees(d):.0f} deg; max is 170")
        length = {i: turn_rate_length * abs(d) * _SMAX for i, d in dth.items()}
        # Tangent lengths (before, after the vertex) of each turn, proportional to its length.
        tan_unit = {}
        for i, d in dth.items():
            disp = _turn_displacement(d, 1.0, np.array([1.0]))[0]
            b = disp[1] / math.sin(d)
            tan_unit[i] = (disp[0] - b * math.cos(d), b)
        scale = dict.fromkeys(corners, 1.0)
        for k in range(n_seg):
            prev, nxt = k, k + 1  # corner at the segment's start and end vertices
            if closed:
                nxt %= n
            used = 0.0
            if prev in length:
                used += length[prev] * tan_unit[prev][1]
            if nxt in length:
                used += length[nxt] * tan_unit[nxt][0]
            if used > 0.98 * seg_len[k]:
                f = 0.98 * seg_len[k] / used
                for c in (prev, nxt):
                    if c in scale:
                        scale[c] = min(scale[c], f)
        for i in corners:
            length[i] *= scale[i]
        self.turn_lengths = length
        before = {i: length[i] * tan_unit[i][0] for i in corners}
        after = {i: length[i] * tan_unit[i][1] for i in corners}

        elements: list[_Element] = []
        s = 0.0
        th = float(seg_th[0])

        def straight(p_start: FloatArray, p_end: FloatArray) -> None:
            nonlocal s
            ln = float(np.linalg.norm(p_end - p_start))
            elements.append(_Element("straight", s, ln, tuple(p_start), th))
            s += ln

        def turn(i: int) -> None:
            nonlocal s, th
            p = pts[i] - before[i] * seg_dir[i - 1]
            elements.append(_Element("turn", s, length[i], tuple(p), th, dth[i]))
            s += length[i]
            th += dth[i]

        if closed:
            a0, b0 = after[0], before[1 % n]
            start = pts[0] + seg_dir[0] * (a0 + (seg_len[0] - a0 - b0) / 2)
            straight(start, pts[1 % n] - b0 * seg_dir[0])
            for k in range(1, n + 1):
                turn(k % n)
                kk = k % n
                end = pts[(kk + 1) % n] - before[(kk + 1) % n] * seg_dir[kk]
                straight(pts[kk] + after[kk] * seg_dir[kk], start if kk == 0 else end)
        else:
            p = pts[0]
            for k in range(n_seg):
                end = pts[k + 1] - (before[k + 1] * seg_dir[k] if k + 1 in before else 0.0)
                straight(p, end)
                if k + 1 in dth:
                    turn(k + 1)
                    p = pts[k + 1] + after[k + 1] * seg_dir[k + 1]
        self.elements = elements
        self.lap_length = s
        self.lap_turn = th - float(seg_th[0])
        self._s0 = np.array([e.s0 for e in elements])

    def _local(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        s = np.asarray(s, dtype=float)
        if self.closed:
            lap = np.floor(s / self.lap_length)
            s = s - lap * self.lap_length
        else:
            lap = np.zeros_like(s)
        idx = np.clip(np.searchsorted(self._s0, s, side="right") - 1, 0, len(self.elements) - 1)
        return s, lap, idx

    def position(self, s: ArrayLike) -> FloatArray:
        """Floor-plane point (N, 2) at arc length s (N,)."""
        s, _, idx = self._local(np.atleast_1d(s))
        out = np.empty((s.shape[0], 2))
        for j in np.unique(idx):
            e = self.elements[j]
            m = idx == j
            ds = s[m] - e.s0
            c, sn = math.cos(e.th0), math.sin(e.th0)
            if e.kind == "straight":
                local = np.stack([ds, np.zeros_like(ds)], axis=1)
            else:
                local = _turn_displacement(e.dth, e.length, ds / e.length)
            out[m] = np.asarray(e.p0) + local @ np.array([[c, sn], [-sn, c]])
        return out

    def heading(self, s: ArrayLike) -> FloatArray:
        """Unwrapped tangent direction (rad, counter-clockwise from world x) at arc length s."""
        s, lap, idx = self._local(np.atleast_1d(s))
        th0 = np.array([e.th0 for e in self.elements])[idx]
        dth = np.array([e.dth for e in self.elements])[idx]
        s0 = self._s0[idx]
        ln = np.array([e.length for e in self.elements])[idx]
        u = np.where(dth != 0.0, (s - s0) / np.maximum(ln, 1e-12), 0.0)
        return th0 + dth * _smoothstep(u) + lap * self.lap_turn

    def turn_spans(self) -> list[tuple[float, float]]:
        """(s_start, s_end) of each turn of one lap (or of the whole open path)."""
        return [(e.s0, e.s1) for e in self.elements if e.kind == "turn"]


class _SpeedProfile:
    """Arc length s(t) from (s, v, pause) keypoints, joined by smoothstep speed changes.

    Between keypoints (s_a, v_a) and (s_b, v_b) the speed goes from v_a to v_b as a degree-7
    smoothstep over tau = 2 (s_b - s_a) / (v_a + v_b), which covers the distance exactly; a
    keypoint with v = 0 may hold for a pause. Before t = 0 the first speed continues; after
    the last keypoint (v = 0) the walker stands still.
    """

    def __init__(self, keypoints: list[tuple[float, float, float, str]]) -> None:
        phases: list[tuple[float, float, float, float, float]] = []  # t0, tau, s0, va, vb
        pauses = []
        t = 0.0
        for i, (s, v, pause, tag) in enumerate(keypoints):
            if pause > 0.0:
                phases.append((t, pause, s, 0.0, 0.0))
                pauses.append((t, t + pause, tag))
                t += pause
            if i + 1 < len(keypoints):
                s_b, v_b = keypoints[i + 1][:2]
                if s_b - s <= 1e-12:
                    continue
                if v + v_b <= 0.0:
                    raise ValueError("speed keypoints: cannot cover distance at zero speed")
                d = 2.0 * (s_b - s) / (v + v_b)
                phases.append((t, d, s, v, v_b))
                t += d
        if not phases:
            phases.append((0.0, 1.0, keypoints[0][0], 0.0, 0.0))
        self.t0, self.tau, self.s0, self.va, self.vb = (
            np.array(c) for c in zip(*phases, strict=True)
        )
        self.t_end = t
        self.s_end = keypoints[-1][0]
        self.v_start = keypoints[0][1] if keypoints[0][2] <= 0.0 else 0.0
        self.pauses = pauses

    def eval(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arc length and speed at times t."""
        t = np.asarray(t, dtype=float)
        i = np.clip(np.searchsorted(self.t0, t, side="right") - 1, 0, len(self.t0) - 1)
        u = np.clip((t - self.t0[i]) / self.tau[i], 0.0, 1.0)
        dv = self.vb[i] - self.va[i]
        s = self.s0[i] + self.tau[i] * (self.va[i] * u + dv * _smoothstep_integral(u))
        v = self.va[i] + dv * _smoothstep(u)
        before = t < 0.0
        s = np.where(before, self.v_start * t, s)
        v = np.where(before, self.v_start, v)
        after = t >= self.t_end
        return np.where(after, self.s_end, s), np.where(after, 0.0, v)

    def time_at(self, s: ArrayLike) -> FloatArray:
        """First time the walker reaches arc length s (bisection; s within the profile)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        lo = np.zeros_like(s)
        hi = np.full_like(s, self.t_end)
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            below = self.eval(mid)[0] < s
            lo = np.where(below, mid, lo)
            hi = np.where(below, hi, mid)
        return hi


def _ramp(va: float, vb: float, a_max: float) -> float:
    """Distance of a smoothstep speed change va -> vb with peak acceleration a_max."""
    return 0.5 * (va + vb) * abs(vb - va) * _SMAX / a_max


def _plan_speed(
    elements: list[tuple[str, float, float]],
    style: WalkStyle,
    v_start: float,
    v_end: float,
    stationary: float,
    pause: float | None,
) -> list[tuple[float, float, float, str]]:
    """Speed keypoints (s, v, pause, tag) along unrolled (kind, s0, length) elements.

    Cruise at ``style.speed`` on straights, slow to ``style.turn_speed`` for every turn; with
    ``pause`` set, stop ``style.stop_distance`` before each turn (where the straight is long
    enough), stand ``pause`` seconds, and set off into the turn.
    """
    kps: list[tuple[float, float, float, str]] = []

    def add(s: float, v: float, hold: float = 0.0, tag: str = "") -> None:
        if kps and abs(s - kps[-1][0]) < 1e-9:
            s0, v0, h0, t0 = kps[-1]
            kps[-1] = (s0, v if hold == 0.0 else 0.0, h0 + hold, tag or t0)
        else:
            kps.append((s, v, hold, tag))

    add(0.0, v_start, stationary if v_start == 0.0 else 0.0, "start")
    vw, vt, am = style.speed, style.turn_speed, style.max_accel
    for j, (kind, s0, ln) in enumerate(elements):
        if kind == "turn":
            add(s0 + ln, vt)
            continue
        v_in = kps[-1][1]
        last = j + 1 == len(elements)
        stop = pause is not None and not last and ln >= 2.0 * style.stop_distance
        end = s0 + ln - (style.stop_distance if stop else 0.0)
        v_out = 0.0 if stop else (v_end if last else vt)
        length = end - s0
        lo = max(v_in, v_out)

        def need(vp: float, v_in: float = v_in, v_out: float = v_out) -> float:
            return _ramp(v_in, vp, am) + _ramp(vp, v_out, am)

        if need(vw) <= length:
            vp = vw
        elif lo > 0.0 and need(lo) <= length:
            a, b = lo, vw
            for _ in range(50):
                m = 0.5 * (a + b)
                a, b = (m, b) if need(m) <= length else (a, m)
            vp = a
        elif lo > 0.0:
            vp = None  # a direct speed change, steeper than max_accel
        else:
            vp = math.sqrt(length * am / _SMAX)
        if vp is not None:
            add(s0 + _ramp(v_in, vp, am), vp)
            add(end - _ramp(vp, v_out, am), vp)
        add(end, v_out, pause if stop else 0.0, "corner" if stop else "")
        if stop:
            add(s0 + ln, vt)
    return kps


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground truth sampled at times ``t`` (N,): poses (N, 4, 4), velocities (N, 3) in the
    world frame, angular velocity of the device in the device frame (N, 3), device
    acceleration in the world frame (N, 3)."""

    t: FloatArray
    T_world_from_cam: FloatArray
    T_world_from_dev: FloatArray
    v_world_cam: FloatArray
    v_world_dev: FloatArray
    omega_dev: FloatArray
    accel_world_dev: FloatArray


@dataclass(eq=False)
class Motion:
    """A handheld walk: pose and its derivatives at any time (vectorised over ``t``).

    Build one with :func:`make_motion`. ``duration`` is the scenario's length; the motion is
    defined at all times (standing still before a stationary start and after the walk ends).
    """

    path: WalkPath
    style: WalkStyle
    duration: float
    stationary: float
    yaw_peak: float
    seed: int
    lever_arm: float = 0.01
    #: Kidnaps, ``(start, seconds, carried)`` on the session clock: over those seconds the
    #: phone is carried ``carried`` seconds of walk further (back, when negative) than
    #: walking would take it (smoothly: :meth:`walk_time`).
    carries: tuple[tuple[float, float, float], ...] = ()
    _speed: _SpeedProfile = field(init=False, repr=False)
    _keypoints: list = field(default_factory=list, repr=False)
    _rand: dict = field(default_factory=dict, repr=False)

    # --- closed-form pose ---------------------------------------------------------------
    def walk_time(self, t: ArrayLike) -> FloatArray:
        """Where along the walk (s of walking) the phone is at session time ``t``: ``t``
        itself, plus what each carry has skipped (a degree-7 smoothstep over its seconds, so
        that the pose stays smooth to its third derivative and the IMU stays finite)."""
        t = np.asarray(t, dtype=float)
        w = t.copy()
        for start, seconds, carried in self.carries:
            w = w + carried * _smoothstep((t - start) / seconds)
        return w

    def _pose_arrays(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """R_world_from_cam (N, 3, 3) and camera position (N, 3) at times t (N,)."""
        st, r = self.style, self._rand
        t = self.walk_time(t)
        s, v = self._speed.eval(t)
        m = v / st.speed  # 1 when walking at full speed, 0 when standing
        xy = self.path.position(s)
        th = self.path.heading(s)
        w_step = 2.0 * math.pi * r["bob_freq"]
        half = 0.5 * w_step * t
        sway = st.sway_amplitude * m * np.sin(half + r["ph_sway"])
        left = np.stack([-np.sin(th), np.cos(th)], axis=1)
        xy = xy + left * sway[:, None]
        z = st.height + st.bob_amplitude * m * np.sin(w_step * t + r["ph_bob"])
        pos = np.concatenate([xy, z[:, None]], axis=1)

        def look(amp: float, key: str) -> FloatArray:
            lam, ph, c = r[key]
            return amp * (c[None, :] * np.sin(2 * np.pi * s[:, None] / lam + ph)).sum(1)

        yaw = th + look(st.look_yaw, "look_yaw")
        yaw = yaw + st.yaw_wobble * m * np.sin(half + r["ph_yaw"])
        pitch = st.pitch + look(st.look_pitch, "look_pitch")
        pitch = pitch + st.pitch_wobble * m * np.sin(w_step * t + r["ph_pitch"])
        roll = st.roll_wobble * m * np.sin(half + r["ph_roll"])
        for (ta, tb), sign in zip(self.pause_intervals, r["pan_sign"], strict=False):
            u = np.clip((t - ta) / (tb - ta), 0.0, 1.0)
            win = np.sin(np.pi * u) ** 4
            yaw = yaw + sign * st.pan_yaw * np.sin(2 * np.pi * u) * win / _PAN_PEAK
            pitch = pitch - st.pan_pitch * win
        R_wb = Rotation.from_euler("ZYX", np.stack([yaw, -pitch, roll], axis=1)).as_matrix()
        return R_wb @ R_BODY_FROM_CAM, pos

    def _dev_arrays(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        R_wc, p_c = self._pose_arrays(t)
        return R_wc @ R_CAM_FROM_DEV, p_c + R_wc[:, :, 0] * self.lever_arm

    @property
    def T_cam_from_dev(self) -> FloatArray:
        """Fixed camera-from-device transform (lever arm along camera x, i.e. device -y)."""
        return make_pose(R_CAM_FROM_DEV, [self.lever_arm, 0.0, 0.0])

    # --- public, vectorised -------------------------------------------------------------
    def pose_cam(self, t: ArrayLike) -> FloatArray:
        """T_world_from_cam, (4, 4) for scalar t or (N, 4, 4)."""
        return self._pose(t, cam=True)

    def pose_dev(self, t: ArrayLike) -> FloatArray:
        """T_world_from_dev (the IMU), (4, 4) or (N, 4, 4)."""
        return self._pose(t, cam=False)

    def _pose(self, t: ArrayLike, cam: bool) -> FloatArray:
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        R, p = self._pose_arrays(ta) if cam else self._dev_arrays(ta)
        T = np.zeros((ta.shape[0], 4, 4))
        T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, p, 1.0
        return T[0] if np.ndim(t) == 0 else T

    def _positions(self, t: FloatArray, body: str) -> FloatArray:
        if body == "cam":
            return self._pose_arrays(t)[1]
        if body == "dev":
            return self._dev_arrays(t)[1]
        raise ValueError(f"body must be 'cam' or 'dev', not {body!r}")

    def velocity(self, t: ArrayLike, body: str = "dev") -> FloatArray:
        """World-frame velocity (m/s) of the device (or camera) origin, (3,) or (N, 3)."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        f = [self._positions(ta + k * _H, body) for k in (-2, -1, 1, 2)]
        v = (f[0] - 8.0 * f[1] + 8.0 * f[2] - f[3]) / (12.0 * _H)
        return v[0] if np.ndim(t) == 0 else v

    def accel_world(self, t: ArrayLike, body: str = "dev") -> FloatArray:
        """World-frame kinematic acceleration (m/s^2, gravity not included), (3,) or (N, 3)."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        f = [self._positions(ta + k * _H, body) for k in (-2, -1, 0, 1, 2)]
        a = (-f[0] + 16.0 * f[1] - 30.0 * f[2] + 16.0 * f[3] - f[4]) / (12.0 * _H**2)
        return a[0] if np.ndim(t) == 0 else a

    def angular_velocity_world(self, t: ArrayLike) -> FloatArray:
        """Angular velocity (rad/s) in world axes (same for camera and device)."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        R = [self._pose_arrays(ta + k * _H)[0] for k in (-2, -1, 0, 1, 2)]
        dR = (R[0] - 8.0 * R[1] + 8.0 * R[3] - R[4]) / (12.0 * _H)
        W = dR @ np.swapaxes(R[2], 1, 2)
        w = 0.5 * np.stack(
            [W[:, 2, 1] - W[:, 1, 2], W[:, 0, 2] - W[:, 2, 0], W[:, 1, 0] - W[:, 0, 1]], axis=1
        )
        return w[0] if np.ndim(t) == 0 else w

    def angular_velocity_dev(self, t: ArrayLike) -> FloatArray:
        """Angular velocity (rad/s) in device (CoreMotion) axes: what an ideal gyro reads."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        w_world = self.angular_velocity_world(ta)
        R_wd = self._dev_arrays(ta)[0]
        w = np.einsum("nji,nj->ni", R_wd, w_world)
        return w[0] if np.ndim(t) == 0 else w

    def speed(self, t: ArrayLike) -> FloatArray:
        """Walking speed along the path (m/s), without bob and sway."""
        return self._speed.eval(np.asarray(t, dtype=float))[1]

    def arc_length(self, t: ArrayLike) -> FloatArray:
        """Distance walked along the path (m) at t."""
        return self._speed.eval(np.asarray(t, dtype=float))[0]

    @property
    def walk_end(self) -> float:
        """Time (s) the walker stops for good (may be after ``duration``)."""
        return self._speed.t_end

    @property
    def pause_intervals(self) -> list[tuple[float, float]]:
        """(t_start, t_end) of each pause at a corner (not the stationary start)."""
        return [(a, b) for a, b, tag in self._speed.pauses if tag == "corner"]

    @property
    def corner_intervals(self) -> list[tuple[float, float]]:
        """(t_start, t_end) of each turn walked before ``duration``."""
        spans = []
        turns = self.path.turn_spans()
        lap = self.path.lap_length
        s_max = float(self._speed.eval(np.array([min(self.duration, self.walk_end)]))[0][0])
        k = 0
        while self.path.closed or k == 0:
            done = True
            for a, b in turns:
                a, b = a + k * lap, b + k * lap
                if b <= s_max:
                    spans.append((a, b))
                    done = False
            if done:
                break
            k += 1
        if not spans:
            return []
        times = self._speed.time_at(np.array(spans).reshape(-1))
        return [(float(a), float(b)) for a, b in times.reshape(-1, 2)]

    def ground_truth(self, t: ArrayLike) -> GroundTruth:
        """Poses, velocities, angular velocity and acceleration at times t (arrays)."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        return GroundTruth(
            t=ta,
            T_world_from_cam=self._pose(ta, cam=True),
            T_world_from_dev=self._pose(ta, cam=False),
            v_world_cam=self.velocity(ta, "cam"),
            v_world_dev=self.velocity(ta, "dev"),
            omega_dev=self.angular_velocity_dev(ta),
            accel_world_dev=self.accel_world(ta, "dev"),
        )

    def trajectory(self, t: ArrayLike, body: str = "cam") -> Trajectory:
        """Ground-truth :class:`Trajectory` of the camera (or device) at times t."""
        ta = np.atleast_1d(np.asarray(t, dtype=float))
        poses = self._pose(ta, cam=body == "cam")
        return Trajectory(ta, poses, {"source": "sim", "body": body, "seed": self.seed})


# Peak of sin(2 pi u) sin^4(pi u) on [0, 1], to normalise the corner pans.
_u = np.linspace(0.0, 1.0, 20001)
_PAN_PEAK = float(np.max(np.sin(2 * np.pi * _u) * np.sin(np.pi * _u) ** 4))
del _u

#: Scenario name -> (minimum yaw-rate peak at corners in deg/s, seconds per lap or None).
SCENARIOS: dict[str, tuple[float, float | None]] = {
    "room-loop": (60.0, 60.0),
    "fast-turns": (120.0, 60.0),
    "path": (60.0, None),
}


def make_motion(
    scenario: str = "room-loop",
    duration: float = 60.0,
    seed: int = 0,
    waypoints: ArrayLike | None = None,
    closed: bool | None = None,
    stationary: float = 1.5,
    yaw_peak: float | None = None,
    lap_time: float | None = -1.0,
    style: WalkStyle | None = None,
    lever_arm: float = 0.01,
) -> Motion:
    """A handheld walk for a named scenario, deterministic in ``seed``.

    ``room-loop``: laps of :func:`room_loop_waypoints` (a 6 x 5 m room, 1 m inside the walls)
    with yaw-rate peaks >= 60 deg/s at the corners; ``fast-turns``: the same with peaks >=
    120 deg/s; ``path``: your ``waypoints`` (M, 2 or 3; open unless ``closed``). Any scenario
    takes ``waypoints`` to override the path. The walker stands still for ``stationary``
    seconds (0 for a moving start), walks at ``style.speed`` on straights and slows for
    corners. ``yaw_peak`` (deg/s) is the guaranteed minimum of the yaw-rate peak at each
    corner. ``lap_time`` (s, closed paths): the walker pauses before each corner and pans
    the camera so that a lap takes this long (60 s for the room scenarios, so 120 s is two
    laps; without pauses a lap takes ~23 s); None walks without pauses; -1 means the
    scenario's default.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; choose from {sorted(SCENARIOS)}")
    default_peak, default_lap = SCENARIOS[scenario]
    style = style or WalkStyle()
    yaw_peak = default_peak if yaw_peak is None else float(yaw_peak)
    if lap_time is not None and lap_time < 0:
        lap_time = default_lap
    if waypoints is None:
        if scenario == "path":
            raise ValueError("the 'path' scenario needs waypoints")
        waypoints = room_loop_waypoints()
        closed = True if closed is None else closed
    closed = bool(closed)
    rng = np.random.default_rng([int(seed), 0x4D4F54])
    lam_lo, lam_hi = style.look_wavelengths

    def look_terms() -> tuple[FloatArray, FloatArray, FloatArray]:
        lam = rng.uniform(lam_lo, lam_hi, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        c = rng.uniform(0.5, 1.0, 3)
        return lam, ph, c / c.sum()

    rand = {
        "bob_freq": style.bob_frequency * rng.uniform(0.95, 1.05),
        "ph_bob": rng.uniform(0, 2 * np.pi),
        "ph_sway": rng.uniform(0, 2 * np.pi),
        "ph_yaw": rng.uniform(0, 2 * np.pi),
        "ph_pitch": rng.uniform(0, 2 * np.pi),
        "ph_roll": rng.uniform(0, 2 * np.pi),
        "look_yaw": look_terms(),
        "look_pitch": look_terms(),
        "pan_sign": rng.choice([-1.0, 1.0], 1000),
    }
    # Corners are designed for a heading-rate peak that leaves room for the look-around and
    # the yaw wobble turning the other way: the total yaw rate still reaches yaw_peak.
    lam, _, c = rand["look_yaw"]
    vt = style.turn_speed
    margin = vt * style.look_yaw * float((c * 2 * np.pi / lam).sum())
    margin += style.yaw_wobble * np.pi * rand["bob_freq"] * vt / style.speed
    design = math.radians(yaw_peak) + margin
    path = WalkPath(waypoints, closed, vt / design)

    lap_elems = [(e.kind, e.s0, e.length) for e in path.elements]
    pause: float | None = None
    if closed and lap_time is not None:
        n_stops = sum(
            1
            for j, (k, _, ln) in enumerate(lap_elems)
            if k == "straight" and j + 1 < len(lap_elems) and ln >= 2 * style.stop_distance
        )
        kps = _plan_speed(lap_elems, style, style.speed, style.speed, 0.0, 0.0)
        t_lap = _SpeedProfile(kps).t_end
        if n_stops and lap_time > t_lap:
            pause = (lap_time - t_lap) / n_stops
    v0 = 0.0 if stationary > 0 else style.speed
    if closed:
        kps = _plan_speed(lap_elems, style, style.speed, style.speed, 0.0, pause)
        t_lap = _SpeedProfile(kps).t_end
        n_laps = max(1, math.ceil((duration - stationary + 10.0) / t_lap) + 1)
        elems: list[tuple[str, float, float]] = []
        for k in range(n_laps):
            for kind, s0, ln in lap_elems:
                s0 += k * path.lap_length
                if elems and kind == "straight" and elems[-1][0] == "straight":
                    elems[-1] = ("straight", elems[-1][1], elems[-1][2] + ln)
                else:
                    elems.append((kind, s0, ln))
    else:
        elems = lap_elems
    keypoints = _plan_speed(elems, style, v0, 0.0, max(stationary, 0.0), pause)
    motion = Motion(
        path,
        style,
        float(duration),
        max(float(stationary), 0.0),
        yaw_peak,
        int(seed),
        float(lever_arm),
        _keypoints=keypoints,
        _rand=rand,
    )
    motion._speed = _SpeedProfile(keypoints)
    return motion
