"""What :class:`~iloco.slam.Slam` keeps of a frame the front end gave a pose for.

A frame's record goes from the warm-up buffer (or straight from the live frame) to fusion:
the stamp it came with (the front end's references name frames by it), its capture time on
the camera clock (the stamp without its jitter, :class:`~iloco.time_offset.FrameClock`) and
the front end's estimate. Every part of the package reads records; none makes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.types import RgbdFrame

FloatArray = NDArray[np.float64]

#: The front end's states whose poses the start and the time offset use.
TRACKED = (
    TrackingState.OK,
    TrackingState.RECOVERED,
    TrackingState.INITIALISING,
    TrackingState.RELOCALISED,
)


@dataclass
class FrameRecord:
    """One frame: ``stamp`` as it came, ``estimate`` the front end's, ``capture`` the stamp
    on the camera's grid (the stamp itself when not given); ``frame`` the images, for the
    live frame only (the warm-up does not hold its images, see ``Slam.process``)."""

    stamp: float
    estimate: PoseEstimate
    capture: float = np.nan
    frame: RgbdFrame | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.capture):
            self.capture = self.stamp
