"""The warm-up frames must exercise the tracking path, or the kernels stay uncompiled."""

from iloco.odometry.base import TrackingState
from iloco.odometry.icp import DepthIcpOdometry
from iloco.odometry.rgbd import RgbdOdometry
from iloco.odometry.warmup import synthetic_frames


def test_synthetic_frames_are_tracked_by_both_front_ends():
    frames = synthetic_frames()
    odometry = RgbdOdometry()
    vo = [odometry.process(f) for f in frames]
    assert all(e is not None for e in vo)
    assert all(e.state == TrackingState.OK and e.inliers >= 30 for e in vo[1:])
    assert vo[-1].info["method"] == "vo" and vo[-1].info["guided"]  # the tracking kernels
    icp = DepthIcpOdometry()
    states = [icp.process(f) for f in frames]
    assert states[-1] is not None and states[-1].ref_t is not None  # ICP measured a motion


_KERNELS_AFTER = r"""
import json, sys
import numba
from numba.core.registry import CPUDispatcher
import iloco.odometry as odo
from iloco.odometry.warmup import warm_up_front_ends


def compiled():
    out = set()
    for name, module in list(sys.modules.items()):
        if name.startswith("iloco.odometry"):
            for attr, value in vars(module).items():
                if isinstance(value, CPUDispatcher) and value.signatures:
                    out.add(f"{name}.{attr}")
    return out


warm_up_front_ends()
before = compiled()
from iloco.recording import SessionReader
from iloco.run import run_source
run_source(SessionReader(sys.argv[1]), "fused", sys.argv[2])
print(json.dumps(sorted(compiled() - before)))
"""


def test_the_warm_up_compiles_every_kernel_a_fused_run_reaches(simulated, tmp_path):
    """A kernel first compiled inside a live session costs seconds of dropped frames: a fresh
    process runs the warm-up, then a fused run, and no odometry kernel may appear after it."""
    import json
    import subprocess
    import sys

    session = simulated("room-loop", duration=10.0)  # the render other tests share
    out = subprocess.run(
        [sys.executable, "-c", _KERNELS_AFTER, str(session), str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []
