"""Where the RGB-D front end leans on depth: the aligner it falls back to when vision fails,
and the joint solve that lets a wall's depth fix what a few texture patches leave loose.

The fallback is any :data:`FrameAligner`; :class:`IcpAligner` (depth ICP,
:mod:`iloco.odometry.icp`) is the usual one, and the one the weak-vision check and the
joint solve need: they reuse its depth pyramids, built once per frame.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from iloco.odometry.joint import icp_depth_stages, joint_refine
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.rgbd_keyframe import Keyframe, PreparedFrame, StageClock, Track
from iloco.odometry.settings import RgbdVoConfig
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]

#: What a fallback aligner is called with: the keyframe's frame, this frame, and the
#: predicted ``T_ref_from_cur``; it returns ``(T_ref_from_cur, covariance or None, info)``
#: or None when it cannot align them.
FrameAligner = Callable[
    [RgbdFrame, RgbdFrame, FloatArray], "tuple[FloatArray, FloatArray | None, dict] | None"
]


class IcpAligner:
    """Depth ICP (:mod:`iloco.odometry.icp`) as a :data:`FrameAligner`.

    The keyframe's depth pyramid is built once and reused for every frame tracked against
    it. ``min_inliers``/``ok`` and degeneracy come from ICP's own result: a degenerate
    alignment is accepted (ICP keeps the prediction in the free directions) but flagged.
    """

    def __init__(self, config=None) -> None:
        from iloco.odometry import icp  # optional module, imported when used

        self._icp = icp
        self.config = config or icp.IcpConfig()
        #: The last few reference frames' pyramids (a new keyframe is also aligned to the
        #: keyframes before it: ``keyframe_anchors``), frames held: an id could be reused.
        self._refs: list[tuple[RgbdFrame, object]] = []
        self._cur_frame: RgbdFrame | None = None
        self._cur_pyramid = None

    def pyramids(self, ref: RgbdFrame, cur: RgbdFrame):
        """The depth pyramids of ``ref`` and ``cur``, each built once (a frame checked by ICP
        and then solved jointly is not prepared twice)."""
        icp, cfg = self._icp, self.config
        ref_pyramid = next((p for f, p in self._refs if f is ref), None)
        if ref_pyramid is None and ref is self._cur_frame:
            ref_pyramid = self._cur_pyramid  # a new keyframe: its pyramid was just built
        if ref_pyramid is None:
            ref_pyramid = icp.prepare(ref.depth, ref.depth_intrinsics, ref.confidence, cfg)
        self._refs = [(f, p) for f, p in self._refs if f is not ref][-3:] + [(ref, ref_pyramid)]
        if self._cur_frame is not cur:
            self._cur_pyramid = icp.prepare(cur.depth, cur.depth_intrinsics, cur.confidence, cfg)
            self._cur_frame = cur
        return ref_pyramid, self._cur_pyramid

    def __call__(
        self,
        ref: RgbdFrame,
        cur: RgbdFrame,
        T_init: FloatArray,
        prior_information: FloatArray | None = None,
    ):
        """Align ``cur`` to ``ref`` from ``T_init``; ``prior_information`` (6x6, right tangent
        at ``T_init``) makes the prediction a soft prior, so that weakly observed directions
        lean on the motion model instead of following depth noise."""
        if ref.depth is None or cur.depth is None:
            return None
        icp, cfg = self._icp, self.config
        ref_pyr, cur_pyr = self.pyramids(ref, cur)
        result = icp.icp_align_pyramids(ref_pyr, cur_pyr, T_init, cfg, prior_information)
        if not result.ok:
            return None
        info = {
            "inliers": int(result.inliers),
            "icp_rmse": float(result.rmse),
            "degenerate": bool(result.degenerate),
            "icp_valid_points": int(result.info.get("valid_points", 0)),
        }
        return np.asarray(result.T_ref_from_cur, float), np.asarray(result.covariance), info


def icp_fallback() -> FrameAligner | None:
    """HOOK: the depth-ICP aligner when :mod:`iloco.odometry.icp` is there, else None."""
    try:
        return IcpAligner()
    except (ImportError, AttributeError):
        return None


def align_depth(
    aligner: FrameAligner,
    prep: PreparedFrame,
    kf: Keyframe,
    T_kf_from_pred: FloatArray,
    prior: FloatArray | None,
    timings: dict[str, float],
) -> tuple[Track | None, str]:
    """``prep`` aligned to ``kf`` by the fallback ``aligner`` from the prediction (an
    :class:`IcpAligner` holds to it with the information ``prior``): the track, or None
    and why."""
    clock = StageClock(timings)
    if isinstance(aligner, IcpAligner):
        result = aligner(kf.frame, prep.frame, T_kf_from_pred, prior)
    else:
        result = aligner(kf.frame, prep.frame, T_kf_from_pred)
    clock("fallback")
    if result is None:
        return None, "fallback failed"
    T, cov, info = result
    return Track(T, cov, int(info.get("inliers", 0)), "fallback", info), ""


def track_joint(
    prep: PreparedFrame,
    kf: Keyframe,
    vision: Track,
    aligner: FrameAligner | None,
    config: RgbdVoConfig,
    timings: dict[str, float],
) -> Track | None:
    """A visual pose from few inliers solved again with the depth (one Gauss-Newton on
    the matches' reprojection and depth ICP's point-to-plane residuals, from the visual
    pose): a few texture patches on a wall leave rotation and translation along it
    entangled, which the wall's depth (and any other plane in view) resolves, while the
    matches fix the directions the planes leave free. None when there is no depth to
    add (vision then stands)."""
    cfg = config
    if (
        not isinstance(aligner, IcpAligner)
        or vision.visual is None
        or len(vision.visual) < 3
        or prep.frame.depth is None
        or kf.frame.depth is None
    ):
        return None
    clock = StageClock(timings)
    ref_pyr, cur_pyr = aligner.pyramids(kf.frame, prep.frame)
    z = vision.visual.depths[np.isfinite(vision.visual.depths)]
    result = joint_refine(
        vision.T_kf_from_cur,
        vision.visual,
        icp_depth_stages(ref_pyr, cur_pyr, aligner.config, cfg.joint_depth_weight)[
            -max(cfg.joint_levels, 1) :
        ],
        None,
        huber=cfg.huber,
        inlier_chi=cfg.pnp_threshold_px / cfg.sigma_px,
        scale_m=float(np.median(z)) if len(z) else 2.0,
    )
    clock("joint")
    inliers = int(result.inliers.sum())
    if result.pairs < aligner.config.min_inliers or inliers < cfg.min_inliers:
        return None
    shift, turn = relative_motion(vision.T_kf_from_cur, result.T_ref_from_cur)
    info = dict(vision.info)
    info.update(
        joint=True,
        icp_pairs=result.pairs,
        degenerate=result.degenerate,
        joint_shift_m=shift,
        joint_turn_deg=float(np.degrees(turn)),
    )
    return Track(
        result.T_ref_from_cur,
        result.covariance,
        inliers,
        vision.method,
        info,
        vision.visual.pixels[result.inliers],
        vision.visual,
    )
