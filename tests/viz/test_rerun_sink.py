"""The rerun sink, checked by reading the saved ``.rrd`` back (entities, counts and values)."""

from __future__ import annotations

import sys
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "publish"))
from sink_helpers import (  # noqa: E402
    FRAME_HZ,
    HEIGHT,
    IMU_PER_FRAME,
    KEYFRAME_EVERY,
    WIDTH,
    features_at,
    map_at,
    pose_at,
    run_session,
)

pytest.importorskip("rerun", reason="rerun-sdk is the 'viewer' extra")
from rerun.chunk import RrdReader  # noqa: E402

from iloco.viz.rerun_sink import RerunSink, parse_targets  # noqa: E402


def read_rrd(path: Path) -> dict[tuple[str, str], list[tuple[float, object]]]:
    """``(entity, component) -> [(capture_time_s, value), ...]`` in time order."""
    out: dict[tuple[str, str], list] = defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = (
            [
                None if v is None else v.total_seconds()
                for v in batch.column("capture_time").to_pylist()
            ]
            if "capture_time" in names
            else [None] * batch.num_rows
        )
        for name in names:
            if ":" not in name:
                continue
            for t, value in zip(times, batch.column(name).to_pylist(), strict=True):
                if value is not None:
                    out[(chunk.entity_path, name)].append((t, value))
    for rows in out.values():
        rows.sort(key=lambda r: -1.0 if r[0] is None else r[0])
    return out


def test_a_saved_recording_holds_every_entity_with_the_right_counts(tmp_path):
    path = tmp_path / "run.rrd"
    sink = RerunSink(
        f"rrd:{path}",
        image_period_s=0.0,
        depth_period_s=0.0,
        image_width=80,
        imu_rate_poses=True,
        background=False,  # every picture, for exact counts (the worker may drop some)
    )
    n = 20
    odometry, group = run_session([sink], n_frames=n, imu_poses=True)
    assert not group.failures
    rrd = read_rrd(path)

    def rows(entity, component):
        return rrd.get((entity, component), [])

    n_imu = n * IMU_PER_FRAME
    # Every pose (frames and IMU-rate predictions), at its capture time.
    cam = rows("/world/camera", "Transform3D:translation")
    assert len(cam) == n + n_imu == len(odometry.estimates)
    times = [t for t, _ in cam]
    np.testing.assert_allclose(times, [e.t for e in odometry.estimates], atol=1e-9)
    for (t, value), (_, mat) in zip(cam, rows("/world/camera", "Transform3D:mat3x3"), strict=True):
        T = pose_at(t)
        np.testing.assert_allclose(value[0], T[:3, 3], atol=1e-6)  # stored as float32
        R = np.array(mat[0]).reshape(3, 3).T  # column-major
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-6)

    # Images (JPEG, downscaled), features, depth, and the two pinholes.
    images = rows("/world/camera/image/rgb", "EncodedImage:blob")
    assert len(images) == n
    import cv2

    picture = cv2.imdecode(np.frombuffer(bytes(images[3][1][0]), np.uint8), cv2.IMREAD_COLOR)
    assert picture.shape == (HEIGHT * 80 // WIDTH, 80, 3)
    features = rows("/world/camera/image/features", "Points2D:positions")
    assert [len(v) for _, v in features] == [len(features_at(i)) for i in range(n)]
    np.testing.assert_allclose(features[4][1], (features_at(4) + 0.5) * 0.5 - 0.5, atol=1e-5)
    assert len(rows("/world/camera/depth/image", "DepthImage:buffer")) == n
    pinhole = rows("/world/camera/image", "Pinhole:resolution")
    assert [v for _, v in pinhole] == [[[80.0, 60.0]]]
    assert rows("/world/camera/depth", "Pinhole:resolution")[0][1] == [[WIDTH / 2, HEIGHT / 2]]

    # IMU plots, one row per sample, three series each.
    gyro = rows("/imu/gyro", "Scalars:scalars")
    assert len(gyro) == n_imu == len(rows("/imu/accel", "Scalars:scalars"))
    imu_times = [
        i / FRAME_HZ + (j + 1) / (FRAME_HZ * IMU_PER_FRAME) for i in range(n) for j in range(5)
    ]
    np.testing.assert_allclose([t for t, _ in gyro], imu_times, atol=1e-9)
    np.testing.assert_allclose([v for _, v in gyro], np.outer(imu_times, [0.1, 0.2, 0.5]))
    assert rows("/imu/accel", "Scalars:scalars")[7][1] == pytest.approx([0.0, 0.0, 9.81])

    # Map at keyframes (at most once a second), loops and tracking in the text logs.
    cloud = rows("/world/map", "Points3D:positions")
    assert len(cloud) == 2  # keyframes at t = 0, 0.5, 1, 1.5; the map every 1 s
    np.testing.assert_allclose(cloud[1][1], map_at(2 * KEYFRAME_EVERY), atol=1e-6)
    events = [v[0] for _, v in rows("/events", "TextLog:text")]
    assert sum("loop closure" in e for e in events) == 1
    assert events[-1].startswith("finished: 20 final poses")
    tracking = [v[0] for _, v in rows("/status/tracking", "TextLog:text")]
    assert tracking == ["tracking ok", "tracking lost", "tracking ok"]
    assert len(rows("/status/inliers", "Scalars:scalars")) == n

    # The online path: its segments, last state of each, hold every frame's position in order.
    online = rows("/world/trajectory/online/0000", "LineStrips3D:strips")
    np.testing.assert_allclose(
        online[-1][1][0], [pose_at(i / FRAME_HZ)[:3, 3] for i in range(n)], atol=1e-6
    )
    optimised = rows("/world/trajectory/optimised", "LineStrips3D:strips")
    assert len(optimised) >= 2  # at t = 1 s and at the loop closure
    assert len(optimised[-1][1][0]) == 3  # the keyframes at 0, 0.5 and 1 s (loop at 1.2 s)
    final = rows("/world/trajectory/final", "LineStrips3D:strips")
    assert len(final) == 1 and len(final[0][1][0]) == n


def test_throttles_and_segments_keep_the_hot_loop_light(tmp_path):
    path = tmp_path / "run.rrd"
    sink = RerunSink(
        f"rrd:{path}",
        image_period_s=0.25,
        depth_period_s=0.5,
        segment_length=6,
        imu_every=5,
        background=False,
    )
    n = 20
    run_session([sink], n_frames=n, imu_poses=True)  # IMU-rate poses are off by default
    rrd = read_rrd(path)
    assert len(rrd[("/world/camera/image/rgb", "EncodedImage:blob")]) == 7  # t = 0, 0.3, .. 1.8
    assert len(rrd[("/world/camera/depth/image", "DepthImage:buffer")]) == 4  # 0, .5, 1, 1.5
    assert len(rrd[("/imu/gyro", "Scalars:scalars")]) == n * IMU_PER_FRAME // 5
    assert len(rrd[("/world/camera", "Transform3D:translation")]) == n  # no IMU-rate poses
    segments = sorted(
        {e for e, c in rrd if e.startswith("/world/trajectory/online/") and "strips" in c}
    )
    assert len(segments) == 4  # 20 positions, 6 per segment, each starting on the last one
    path_points = []
    for k, entity in enumerate(segments):
        strip = np.array(rrd[(entity, "LineStrips3D:strips")][-1][1][0])
        path_points.extend(strip if k == 0 else strip[1:])  # each starts on the last one
        assert len(strip) <= 6
    np.testing.assert_allclose(
        path_points, [pose_at(i / FRAME_HZ)[:3, 3] for i in range(n)], atol=1e-6
    )


def test_pictures_encoded_in_the_background_are_dropped_never_reordered(tmp_path):
    path = tmp_path / "run.rrd"
    sink = RerunSink(f"rrd:{path}", image_period_s=0.0, depth_period_s=0.0)
    n = 40
    run_session([sink], n_frames=n)
    rrd = read_rrd(path)
    image_times = [t for t, _ in rrd[("/world/camera/image/rgb", "EncodedImage:blob")]]
    depth_times = [t for t, _ in rrd[("/world/camera/depth/image", "DepthImage:buffer")]]
    assert len(image_times) + len(depth_times) + sink.worker.dropped == 2 * n
    assert sink.worker.failed == 0
    frame_times = [i / FRAME_HZ for i in range(n)]
    for times in (image_times, depth_times):
        assert set(np.round(times, 9)) <= set(np.round(frame_times, 9))
        assert times[-1] == pytest.approx(frame_times[-1])  # the latest one always makes it
    features = rrd[("/world/camera/image/features", "Points2D:positions")]
    assert [len(v) for _, v in features] == [
        len(features_at(round(t * FRAME_HZ))) for t in image_times
    ]


def test_the_web_viewer_serves_on_localhost(tmp_path):
    import socket

    ports = []
    for _ in range(2):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    sink = RerunSink(["web", f"rrd:{tmp_path / 'also.rrd'}"], grpc_port=ports[0], web_port=ports[1])
    assert sink.url == f"rerun+http://127.0.0.1:{ports[0]}/relay"
    assert sink.page == f"http://localhost:{ports[1]}/?url={sink.url}"
    assert _listening_address(ports[0]) == "127.0.0.1"  # the data stay on this machine
    page = urllib.request.urlopen(f"http://127.0.0.1:{ports[1]}/", timeout=10).read()
    assert b"<html" in page.lower() or b"<!doctype" in page.lower()
    run_session([sink], n_frames=3)
    assert len(read_rrd(tmp_path / "also.rrd")[("/world/camera", "Transform3D:translation")]) == 3
    # The next run (iloco serve: the next phone session) joins the same server and viewer.
    again = RerunSink("web", grpc_port=ports[0], web_port=ports[1])
    assert again.url == sink.url
    _, group = run_session([again], n_frames=3)
    assert not group.failures


def _listening_address(port: int) -> str | None:
    """The IPv4 address a local TCP port listens on, from /proc/net/tcp (Linux)."""
    table = Path("/proc/net/tcp")
    if not table.exists():
        pytest.skip("no /proc/net/tcp to read listening sockets from")
    for line in table.read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        ip_hex, port_hex = local.split(":")
        if int(port_hex, 16) == port and state == "0A":  # LISTEN
            return ".".join(str(int(ip_hex[i : i + 2], 16)) for i in (6, 4, 2, 0))
    return None


def test_a_viewer_that_fails_never_reaches_the_loop(tmp_path):
    sink = RerunSink(f"rrd:{tmp_path / 'run.rrd'}", background=False)

    def gone(*args, **kwargs):
        raise RuntimeError("gRPC has been unable to connect")

    sink.rec.log = gone
    sink.rec.send_columns = gone
    _, group = run_session([sink], n_frames=5)
    assert not group.failures  # the sink kept itself in the group
    assert sink.errors >= 5


def test_targets_are_checked():
    assert parse_targets("web,rrd:a.rrd") == ["web", "rrd:a.rrd"]
    assert parse_targets(["out/run.rrd", "native"]) == ["rrd:out/run.rrd", "native"]
    for bad in ("", "rrd:", "browser"):
        with pytest.raises(ValueError):
            parse_targets(bad)
