"""Speed of the simulator's renderer on one core: frames per second at the default sizes.

Run as ``python bench/bench_render.py``; prints a table and writes bench/results/render.json.
The target is 20 frames/s for colour (640x360) plus depth (320x180) without motion blur.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# One core, as the target says; must be set before numba and numpy start their threads.
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from iloco.geometry import make_pose, so3_exp  # noqa: E402
from iloco.sim.render import default_intrinsics, render_colour, render_depth  # noqa: E402
from iloco.sim.scene import build_scene  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "render.json"
BLUR_POSES = 3
# A 1/60 s exposure while turning at 1 rad/s: sub-poses 8 ms apart.
SPIN = np.stack(
    [
        make_pose(so3_exp([0.0, 1.0 / 60 * (k / (BLUR_POSES - 1) - 0.5), 0.0]))
        for k in range(BLUR_POSES)
    ]
)

_COLD = """
import time, numpy as np
t0 = time.perf_counter()
from iloco.sim.render import default_intrinsics, render_colour, render_depth
from iloco.sim.scene import build_scene
scene = build_scene("room", 0)
K = default_intrinsics()
t1 = time.perf_counter()
render_colour(scene, K, np.eye(4), np.random.default_rng(0))
render_depth(scene, K.scaled(320, 180), np.eye(4), np.random.default_rng(0))
print(time.perf_counter() - t1)
"""


def cold_start_s() -> float:
    """Seconds of the first colour + depth render with an empty numba cache (compiling)."""
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run(
            [sys.executable, "-c", _COLD], env=env, capture_output=True, text=True, check=True
        )
    return float(out.stdout.strip().splitlines()[-1])


def walk(scene, n: int) -> list[np.ndarray]:
    """Camera poses along the scene's path, looking ahead and a little around."""
    wp = scene.waypoints
    path = np.vstack([wp, wp[:1]]) if scene.closed else wp
    seg = np.linspace(0, len(path) - 1, n, endpoint=False)
    poses = []
    for i, s in enumerate(seg):
        k = int(s)
        p = path[k] + (s - k) * (path[k + 1] - path[k])
        d = path[k + 1] - path[k]
        yaw = np.arctan2(d[1], d[0]) + 0.6 * np.sin(i)
        fwd = np.array([np.cos(yaw), np.sin(yaw), -0.1])
        fwd /= np.linalg.norm(fwd)
        right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        down = np.cross(fwd, right)
        poses.append(make_pose(np.column_stack([right, down, fwd]), p))
    return poses


def rate(fn, poses) -> dict:
    fn(poses[0])
    times = []
    for T in poses:
        t0 = time.perf_counter()
        fn(T)
        times.append(time.perf_counter() - t0)
    t = np.array(times)
    return {
        "fps_median": float(1 / np.median(t)),
        "ms_median": float(1e3 * np.median(t)),
        "ms_p90": float(1e3 * np.percentile(t, 90)),
    }


def main() -> None:
    colour_k = default_intrinsics()
    depth_k = colour_k.scaled(320, 180)
    rng = np.random.default_rng(0)
    rows = {}
    t0 = time.perf_counter()
    render_colour(build_scene("room", 0), colour_k, np.eye(4), rng)
    warm_first = time.perf_counter() - t0
    for name in ("room", "two_rooms", "corridor", "long_walk"):
        scene = build_scene(name, 0)
        poses = walk(scene, 30)

        def both(T, scene=scene):
            render_colour(scene, colour_k, T, rng)
            render_depth(scene, depth_k, T, rng)

        rows[name] = {
            "boxes": scene.n_boxes,
            "colour": rate(lambda T, s=scene: render_colour(s, colour_k, T, rng), poses),
            "depth": rate(lambda T, s=scene: render_depth(s, depth_k, T, rng), poses),
            "colour+depth": rate(both, poses),
            f"colour blur K={BLUR_POSES}": rate(
                lambda T, s=scene: render_colour(s, colour_k, T @ SPIN, rng), poses
            ),
        }
    cold = cold_start_s()
    cols = list(next(iter(rows.values())).keys())[1:]
    print(
        f"renderer frames/s (median over 30 poses), colour {colour_k.width}x{colour_k.height}, "
        f"depth {depth_k.width}x{depth_k.height}, one thread"
    )
    print(f"{'scene':<12}{'boxes':>6}" + "".join(f"{c:>20}" for c in cols))
    for name, row in rows.items():
        print(
            f"{name:<12}{row['boxes']:>6}" + "".join(f"{row[c]['fps_median']:>20.1f}" for c in cols)
        )
    print(
        f"first render, empty numba cache (compiling): {cold:.1f} s; "
        f"with the cache warm: {warm_first:.2f} s"
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "machine": {
                    "python": platform.python_version(),
                    "cpu": platform.processor() or platform.machine(),
                    "cores_used": 1,
                },
                "colour_size": [colour_k.width, colour_k.height],
                "depth_size": [depth_k.width, depth_k.height],
                "blur_poses": BLUR_POSES,
                "cold_start_s": cold,
                "warm_first_render_s": warm_first,
                "scenes": rows,
            },
            indent=2,
        )
    )
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
