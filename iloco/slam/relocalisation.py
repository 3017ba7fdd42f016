"""Long losses and relocalisation: when the Slam is lost beyond what re-tracking bridges,
which of the pose graph's odometry crosses the loss, and when a loop put the stretch after
it back in the map.

The front end bridges a short loss itself (re-tracking against recent frames and
keyframes), with the IMU carrying the pose meanwhile. When it has not tracked for
``lost_after_s`` the Slam is **lost**: the camera may come back anywhere (the phone was
carried off, the IMU perhaps off too). From then on:

- when the front end comes back by re-tracking its own map (``recovered``), the loss was
  bridged after all: nothing to relocalise;
- when it starts a map of its own instead (a keyframe it did not track), the odometry into
  the first pose-graph keyframe of that map is **free** (``free_sigma``): where the IMU put
  it stays the guess, but loosely, so that the first loop from the new stretch to the map
  moves the whole stretch where the map has it. The loop gates read the same loose
  covariance: the chi-square gate cannot judge a loop across a loss and leaves it to
  verification and consistency;
- while the front end tracks in its new map (**relocalising**), the
  loop closer's place recognition, verification and consistency run as for any keyframe, and
  a confirmed loop between a keyframe after the loss and one before it is the
  **relocalisation**: the map-from-odometry correction is set from the loop at once (the
  map's pose of the old keyframe, the loop, the new one's odometry pose), so that the online
  pose is in the map's frame without waiting for the pose graph's solution, which refines it
  when it comes; the estimate of that frame says ``relocalised``;
- after ``give_up_after_s`` of tracking without one the Slam stops saying it relocalises
  (the stretch stays in the IMU's guess; a later loop still joins it).

States in the estimates: ``lost`` while lost; the front end's own while relocalising, with
``info["relocalising"]``; ``relocalised`` on the first frame in the map again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.config import RelocalisationConfig
from iloco.estimates import TrackingState
from iloco.slam.records import TRACKED

FloatArray = NDArray[np.float64]

TRACKING, LOST, RELOCALISING = "tracking", "lost", "relocalising"


@dataclass
class Loss:
    """One long loss, as ``run.json`` keeps it (times on the IMU clock)."""

    #: The last frame the front end tracked before it, and when it became a loss.
    lost_at: float
    declared_at: float
    #: The first keyframe of the front end's new map: the odometry into it is free.
    first_free: int | None = None
    tracking_back_at: float | None = None
    #: The front end re-tracked its own map when it came back: nothing to relocalise.
    bridged: bool = False
    relocalised_at: float | None = None
    #: The loop that relocalised (match before the loss, query after it), and how far its
    #: solution moved the newest keyframe (m).
    loop: tuple[int, int] | None = None
    jump_m: float | None = None
    gave_up_at: float | None = None

    def as_dict(self) -> dict:
        out = asdict(self)
        out["loop"] = list(self.loop) if self.loop else None
        return out


class Relocalisation:
    """The Slam's long-loss bookkeeping (see the module docstring)."""

    def __init__(self, config: RelocalisationConfig) -> None:
        self.config = config
        self.state = TRACKING
        self.losses: list[Loss] = []
        self._tracked_t: float | None = None
        self._announce = False  # the next frame's estimate says "relocalised"
        self._new_map = False  # the front end started a new map: the next keyframe is free

    @property
    def current(self) -> Loss | None:
        return self.losses[-1] if self.losses and self.state != TRACKING else None

    def frame(self, t: float, state: TrackingState, keyframe: bool) -> TrackingState | None:
        """A fused frame at ``t``, the front end's ``state`` of it and whether it made a
        keyframe: the state its estimate says instead of the front end's (None: its own)."""
        cfg = self.config
        tracked = state in TRACKED
        loss = self.current
        if tracked:
            self._tracked_t = t
            if self.state == LOST and loss is not None:
                loss.tracking_back_at = t
                if state == TrackingState.RECOVERED and loss.first_free is None:
                    # Re-tracked against its own map: the front end bridged it after all.
                    loss.bridged = True
                    self.state = TRACKING
                else:
                    self.state = RELOCALISING
            elif self.state == RELOCALISING and loss is not None:
                back = loss.tracking_back_at if loss.tracking_back_at is not None else t
                if t - back > cfg.give_up_after_s:
                    loss.gave_up_at = t
                    self.state = TRACKING
        elif self.state != LOST and self._tracked_t is not None:
            if t - self._tracked_t > cfg.lost_after_s:
                if self.state == RELOCALISING and loss is not None:
                    self.state = LOST  # lost again before relocalising: the same loss
                else:
                    self.losses.append(Loss(lost_at=self._tracked_t, declared_at=t))
                    self.state = LOST
        if self.state == LOST and keyframe and not tracked:
            self._new_map = True  # the front end starts a map of its own here
        if self._announce:
            self._announce = False
            return TrackingState.RELOCALISED
        return TrackingState.LOST if self.state == LOST else None

    def keyframe_is_free(self, index: int) -> bool:
        """Whether keyframe ``index`` (made now) hangs from the one before by free odometry:
        the first made since the front end started a map of its own while lost."""
        loss = self.current
        if not self._new_map or loss is None:
            return False
        self._new_map = False
        if loss.first_free is None:
            loss.first_free = int(index)
        return True

    def free_covariance(self) -> FloatArray:
        rot, trans = self.config.free_sigma
        return np.diag([rot**2] * 3 + [trans**2] * 3)

    @property
    def relocalise_before(self) -> int | None:
        """While relocalising: the new map's first keyframe (the map before it is where to
        look, however recent); else None."""
        loss = self.current
        if self.state != RELOCALISING or loss is None:
            return None
        return loss.first_free

    def crosses(self, match: int, query: int) -> bool:
        """Whether a loop now in the pose graph joins the current loss's new map to the map
        before it (then it relocalises: :meth:`relocalised`)."""
        loss = self.current
        if loss is None or loss.first_free is None or self.state == TRACKING:
            return False
        return min(match, query) < loss.first_free <= max(match, query)

    def relocalised(self, t: float, loop: tuple[int, int], jump_m: float) -> None:
        """The online pose is in the map's frame again from ``t`` (the loop ``(match,
        query)`` moved it by ``jump_m``)."""
        loss = self.current
        if loss is None:
            return
        loss.loop, loss.jump_m, loss.relocalised_at = loop, float(jump_m), t
        if loss.tracking_back_at is None:
            loss.tracking_back_at = t
        self.state = TRACKING
        self._announce = True

    def report(self) -> dict:
        """``run.json``'s relocalisation section."""
        return {
            "enabled": self.config.enabled,
            "state": self.state,
            "losses": [loss.as_dict() for loss in self.losses],
            "relocalised": sum(loss.relocalised_at is not None for loss in self.losses),
        }
