"""How good is CoreMotion's bias-corrected rotationRate? Measured against ARKit's poses.

Recording: ``../shared/data/iphone-arkit-imu-44s`` (ios_logger). Per ARKit interval (60 Hz)
the mean rate of rotationRate (trapezoid integral, clock offset fitted) minus ARKit's
``Log(R_k^T R_k+1) / dt`` (device axes, ``R_arkitcam_from_dev`` of the data README) is the
residual; it prints the residual's mean, 5 s window means, Allan deviation, CoreMotion's own
correction ``raw - rotationRate`` per 5 s, and the rms rotation error of integrating
rotationRate alone over windows of T s, next to :mod:`iloco.sim.imu`'s model on ARKit's motion.
The figures are in :mod:`iloco.sim.imu`'s docstring.
Run: ``python bench/bench_coremotion_residual.py``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from iloco.geometry import R_ARKITCAM_FROM_DEV, rotation_from_quat, so3_exp, so3_log
from iloco.sim.imu import COREMOTION_RESIDUAL, coremotion_rate_residual

DATA = Path(os.environ.get("ILOCO_SHARED_DATA", Path(__file__).parents[2] / "shared" / "data"))


def _clean(a: np.ndarray) -> np.ndarray:
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a[np.concatenate([[True], np.diff(a[:, 0]) > 1e-6])]


def interval_means(t: np.ndarray, w: np.ndarray, bounds: np.ndarray, d: float) -> np.ndarray:
    """Mean of instantaneous samples ``w(t)`` over ``[bounds[k] + d, bounds[k+1] + d]``."""
    c = np.zeros_like(w)
    c[1:] = np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t)[:, None], axis=0)
    cb = np.column_stack([np.interp(bounds + d, t, c[:, i]) for i in range(3)])
    return np.diff(cb, axis=0) / np.diff(bounds)[:, None]


def window_rotation_error(ta, R, w, i0, i1, T):
    """rms (deg) of the rotation error of integrating ``w`` alone over T s windows, 1 s apart."""
    dt = np.diff(ta)
    Ri = [np.eye(3)]
    for k in range(i0, i1):
        Ri.append(Ri[-1] @ so3_exp(w[k] * dt[k]))
    Ri, Rt = np.array(Ri), R[i0 : i1 + 1]
    n, e = int(round(T * 60)), []
    for s in range(0, len(Ri) - 1 - n, 60):
        e.append(np.sum(so3_log((Rt[s].T @ Rt[s + n]) @ (Ri[s].T @ Ri[s + n]).T) ** 2))
    return float(np.rad2deg(np.sqrt(np.mean(e))))


def main() -> None:
    folder = DATA / "iphone-arkit-imu-44s"
    if not folder.exists():
        raise SystemExit(f"{folder} is absent")
    m = _clean(np.loadtxt(folder / "MotARH.txt", delimiter=","))
    g = _clean(np.loadtxt(folder / "Gyro.txt", delimiter=","))
    a = _clean(np.loadtxt(folder / "ARposes.txt", delimiter=","))
    t0 = a[0, 0]
    tm, rr, tg, raw, ta = m[:, 0] - t0, m[:, 1:4], g[:, 0] - t0, g[:, 1:4], a[:, 0] - t0
    R = rotation_from_quat(a[:, [5, 6, 7, 4]]) @ R_ARKITCAM_FROM_DEV  # file: w x y z
    wa = np.array([so3_log(R[k].T @ R[k + 1]) for k in range(len(ta) - 1)]) / np.diff(ta)[:, None]
    lo, hi = max(tm[0], tg[0]) + 0.1, min(tm[-1], tg[-1]) - 0.1
    i0, i1 = int(np.searchsorted(ta, lo)), int(np.searchsorted(ta, hi)) - 1
    sl = slice(i0, i1)

    def rms_at(d: float) -> float:
        r = interval_means(tm, rr, ta, d)[sl] - wa[sl]
        return float(np.sqrt(np.mean((r - r.mean(0)) ** 2)))

    d = min(np.arange(-0.03, 0.03, 0.0005), key=rms_at)
    mr = interval_means(tm, rr, ta, d)
    r = mr[sl] - wa[sl]
    tc = 0.5 * (ta[:-1] + ta[1:])[sl]
    np.set_printoptions(precision=4, suppress=True, linewidth=140)
    print(f"clock offset {d * 1e3:.1f} ms; |w| mean {np.linalg.norm(wa[sl], axis=1).mean():.3f}")
    print("residual mean over the run (rad/s):", r.mean(0))
    X = np.column_stack([np.ones(len(r)), wa[sl]])
    coef = np.linalg.lstsq(X, r, rcond=None)[0]
    print("fit b + M w: b", coef[0], "diag(M) (scale)", np.diag(coef[1:].T))
    means = np.array([r[(tc >= s) & (tc < s + 5)].mean(0) for s in np.arange(tc[0], tc[-1] - 5, 5)])
    print("5 s window means (rad/s), rows = axes:\n", means.T)
    print("rms of 5 s window means:", np.sqrt((means**2).mean(0)))
    for k in (60, 120, 300, 600):
        c = np.vstack([np.zeros(3), np.cumsum(r, 0)])
        avg = (c[k:] - c[:-k]) / k
        print(
            f"Allan deviation at {k / 60:4.1f} s:",
            np.sqrt(0.5 * np.mean((avg[k:] - avg[:-k]) ** 2, 0)),
        )
    raw_at = np.column_stack([np.interp(tm, tg, raw[:, i]) for i in range(3)])
    corr = [(raw_at - rr)[(tm >= s) & (tm < s + 5)].mean(0) for s in np.arange(0, 40, 5)]
    print("CoreMotion's correction raw - rotationRate per 5 s:\n", np.array(corr).T)
    nm = COREMOTION_RESIDUAL
    dt = np.diff(ta)
    Ts = (1, 2, 5, 10, 20, 30, 40)
    real = [window_rotation_error(ta, R, mr, i0, i1, T) for T in Ts]
    model = np.mean(
        [
            [
                window_rotation_error(
                    ta,
                    R,
                    wa
                    + coremotion_rate_residual(
                        dt,
                        nm.corrected_rate_offset,
                        nm.corrected_rate_sigma,
                        nm.corrected_rate_tau,
                        rng := np.random.default_rng([s, 7]),
                    )
                    + nm.gyro_noise / np.sqrt(dt)[:, None] * rng.standard_normal((len(dt), 3)),
                    i0,
                    i1,
                    T,
                )
                for T in Ts
            ]
            for s in range(6)
        ],
        axis=0,
    )
    print("T (s)                  ", Ts)
    print("rotationRate alone (deg)", np.round(real, 2))
    print("simulator model (deg)   ", np.round(model, 2))


if __name__ == "__main__":
    main()
