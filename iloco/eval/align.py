"""Aligning an estimate to its reference: Umeyama in SE(3) or Sim(3), or from poses.

An estimate lives in a frame of its own (its first pose, or an arbitrary gravity-aligned
frame); before errors mean anything it must be expressed in the reference's frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import project_to_so3
from iloco.types import Trajectory

AlignMethod = Literal["se3", "sim3", "none"]
ALIGN_METHODS: tuple[str, ...] = ("se3", "sim3", "none")


@dataclass(frozen=True)
class Alignment:
    """``p_ref = scale * R @ p_est + t``."""

    method: str
    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]
    scale: float = 1.0

    @property
    def matrix(self) -> NDArray[np.float64]:
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation
        return T

    def apply(self, trajectory: Trajectory) -> Trajectory:
        return trajectory.transformed(self.matrix, scale=self.scale)

    def as_dict(self) -> dict:
        return {
            "method": self.method,
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
            "scale": self.scale,
        }

    @classmethod
    def from_dict(cls, data: dict) -> Alignment:
        """The alignment :meth:`as_dict` wrote (``metrics.json``'s ``alignment``)."""
        return cls(
            str(data.get("method", "se3")),
            np.asarray(data["rotation"], dtype=float),
            np.asarray(data["translation"], dtype=float),
            float(data.get("scale", 1.0)),
        )


IDENTITY = Alignment("none", np.eye(3), np.zeros(3), 1.0)


def umeyama(
    source: ArrayLike, target: ArrayLike, with_scale: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Least-squares ``(R, t, s)`` with ``target ~ s R source + t`` (Umeyama 1991).

    Raises when the points cannot fix a rotation (fewer than 3, or all on one line).
    """
    src = np.asarray(source, dtype=float)
    dst = np.asarray(target, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"need two (N, 3) point sets, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"alignment needs at least 3 matched poses, got {n}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_src, dst - mu_dst
    var_src = float(np.mean(np.sum(xs * xs, axis=1)))
    cov = xd.T @ xs / n
    U, d, Vt = np.linalg.svd(cov)
    if d[1] <= 1e-12 * max(d[0], 1e-300) or var_src <= 1e-24:
        raise ValueError("alignment is degenerate: the matched positions lie on a point or a line")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / var_src) if with_scale else 1.0
    t = mu_dst - s * R @ mu_src
    return R, t, s


def align_from_poses(reference: Trajectory, estimate: Trajectory) -> Alignment:
    """Rigid alignment from whole poses (rotation and position) of matched pairs.

    Unlike Umeyama on positions it is well posed over a few poses of a camera standing
    still, which is how a drift measurement "aligned on the first seconds" starts.
    """
    if len(reference) != len(estimate) or len(reference) == 0:
        raise ValueError("need matched, non-empty trajectories")
    # Chordal mean of R_ref R_est^T, then the translation that matches the centroids.
    M = np.einsum("nij,nkj->ik", reference.rotations, estimate.rotations)
    R = project_to_so3(M)
    t = reference.positions.mean(axis=0) - R @ estimate.positions.mean(axis=0)
    return Alignment("se3-poses", R, t, 1.0)


def align_trajectory(
    reference: Trajectory, estimate: Trajectory, method: str = "se3", first: int | None = None
) -> Alignment:
    """The alignment of matched ``estimate`` onto ``reference`` (optionally on the first N)."""
    if method not in ALIGN_METHODS:
        raise ValueError(f"unknown alignment {method!r}; choose one of {', '.join(ALIGN_METHODS)}")
    if method == "none":
        return IDENTITY
    n = len(reference) if first is None else min(first, len(reference))
    R, t, s = umeyama(estimate.positions[:n], reference.positions[:n], with_scale=method == "sim3")
    return Alignment(method, R, t, s)
