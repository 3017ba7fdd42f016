"""Visual-inertial SLAM over events: :class:`Slam` (the coordinator, :mod:`iloco.slam.core`,
whose docstring tells the flow) and its parts, each a plain class or function:

- :mod:`~iloco.slam.timing`: the camera-IMU time offset and the frames' de-jittered stamps;
- :mod:`~iloco.slam.gyro_hint`: the gyro's rotation between frames, for the front end;
- :mod:`~iloco.slam.startup`: gravity, the world's axes, velocity and gyro bias at the start;
- :mod:`~iloco.slam.keyframe_fusion`: frames into the smoother, keyframes and their measurements;
- :mod:`~iloco.slam.graph_feed`: the smoother's keyframes as the pose graph's odometry;
- :mod:`~iloco.slam.outputs` and :mod:`~iloco.slam.stats`: trajectories, summary, timings;
- :mod:`~iloco.slam.records`: what is kept of each frame.
"""

from iloco.slam.core import Slam, dev_from_cam
from iloco.slam.records import TRACKED, FrameRecord

__all__ = ["TRACKED", "FrameRecord", "Slam", "dev_from_cam"]
