"""The Foxglove WebSocket server, checked by a minimal client of the Foxglove WS protocol."""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

import numpy as np
import pytest
from sink_helpers import HEIGHT, KEYFRAME_EVERY, WIDTH, map_at, pose_at, run_session

from iloco.geometry import quat_from_rotation

pytest.importorskip("foxglove", reason="foxglove-sdk is the 'publish' extra")
websockets = pytest.importorskip("websockets")

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration  # noqa: E402
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage  # noqa: E402
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform  # noqa: E402
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud  # noqa: E402
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame  # noqa: E402
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame  # noqa: E402

from iloco.publish.foxglove import FoxgloveSink  # noqa: E402

DECODERS = {
    "/iloco/pose": PoseInFrame,
    "/iloco/tf": FrameTransform,
    "/iloco/trajectory": PosesInFrame,
    "/iloco/image": CompressedImage,
    "/iloco/camera_info": CameraCalibration,
    "/iloco/map": PointCloud,
}


class Client(threading.Thread):
    """Subscribes to ``topics`` and collects the decoded messages, on its own event loop.

    ``hang_up_after``: close the connection after that many messages (a client that leaves).
    """

    def __init__(self, port: int, topics, hang_up_after: int | None = None) -> None:
        super().__init__(daemon=True)
        self.port, self.topics, self.hang_up_after = port, list(topics), hang_up_after
        self.messages: dict[str, list] = {t: [] for t in self.topics}
        self.advertised: dict[str, dict] = {}
        self.subscribed = threading.Event()
        self.stop = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            asyncio.run(self._main())
        except websockets.ConnectionClosedOK:
            pass  # the server stopped at the end of the run
        except BaseException as err:  # reported by the test
            self.error = err

    async def _main(self) -> None:
        url = f"ws://127.0.0.1:{self.port}"
        async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
            while not all(t in self.advertised for t in self.topics):
                msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
                if msg["op"] == "advertise":
                    self.advertised.update({c["topic"]: c for c in msg["channels"]})
            subs = [
                {"id": i, "channelId": self.advertised[t]["id"]} for i, t in enumerate(self.topics)
            ]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            self.subscribed.set()
            count = 0
            while not self.stop.is_set():
                try:
                    data = await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                if isinstance(data, str) or data[0] != 1:  # 1: message data
                    continue
                sub_id, _log_time = struct.unpack_from("<IQ", data, 1)
                topic = self.topics[sub_id]
                message = DECODERS[topic]()
                message.ParseFromString(data[13:])
                self.messages[topic].append(message)
                count += 1
                if self.hang_up_after is not None and count >= self.hang_up_after:
                    return


def _wait(predicate, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(0.01)


def _subscribed(sink, client: Client) -> None:
    client.subscribed.wait(10)
    channels = {
        "/iloco/pose": sink.pose_channel,
        "/iloco/tf": sink.tf_channel,
        "/iloco/trajectory": sink.trajectory_channel,
        "/iloco/image": sink.image_channel,
        "/iloco/camera_info": sink.calibration_channel,
        "/iloco/map": sink.map_channel,
    }
    _wait(lambda: all(channels[t].has_sinks() for t in client.topics))


def test_a_client_receives_every_pose_and_the_other_topics():
    sink = FoxgloveSink(
        port=0, image_period_s=0.25, image_width=80, trajectory_period_s=0.5, background=False
    )
    assert sink.host == "127.0.0.1" and sink.port > 0
    client = Client(sink.port, DECODERS)
    client.start()
    _subscribed(sink, client)
    n = 20
    odometry, group = run_session([sink], n_frames=n, imu_poses=True)
    assert not group.failures
    _wait(lambda: len(client.messages["/iloco/trajectory"]) >= 5)  # 4 throttled + the final
    client.stop.set()
    client.join(5)
    assert client.error is None

    poses = client.messages["/iloco/pose"]
    frames = [e for e in odometry.estimates if e.info["phase"] != "imu"]
    assert len(poses) == n  # IMU-rate predictions are off by default
    for msg, est in zip(poses, frames, strict=True):
        assert msg.frame_id == "world"
        assert msg.timestamp.seconds + 1e-9 * msg.timestamp.nanos == pytest.approx(est.t, abs=1e-8)
        T = pose_at(est.t)
        p, q = msg.pose.position, msg.pose.orientation
        np.testing.assert_allclose([p.x, p.y, p.z], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose([q.x, q.y, q.z, q.w], quat_from_rotation(T[:3, :3]), atol=1e-12)

    tfs = client.messages["/iloco/tf"]
    assert len(tfs) == n
    assert (tfs[3].parent_frame_id, tfs[3].child_frame_id) == ("world", "camera")
    np.testing.assert_allclose(
        [tfs[3].translation.x, tfs[3].translation.y, tfs[3].translation.z], pose_at(0.3)[:3, 3]
    )

    images = client.messages["/iloco/image"]
    assert len(images) == 7  # every 0.25 s of 2 s at 10 Hz: t = 0, 0.3, 0.6, ... 1.8
    assert images[0].format == "jpeg" and images[0].data[:2] == b"\xff\xd8"
    calibration = client.messages["/iloco/camera_info"][0]
    assert (calibration.width, calibration.height) == (80, 80 * HEIGHT // WIDTH)
    assert calibration.K[0] == pytest.approx(140.0 * 80 / WIDTH)

    clouds = client.messages["/iloco/map"]
    assert len(clouds) == 2  # keyframes every 0.5 s, the map at most every 1 s: t = 0 and 1
    for k, cloud in enumerate(clouds):
        pts = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, 3)
        np.testing.assert_allclose(pts, map_at(KEYFRAME_EVERY * k * 2), rtol=1e-6, atol=1e-6)

    final = client.messages["/iloco/trajectory"][-1]
    assert len(final.poses) == n
    np.testing.assert_allclose(final.poses[-1].position.z, pose_at(1.9)[2, 3])


def test_a_client_that_leaves_mid_stream_never_reaches_the_loop():
    sink = FoxgloveSink(port=0)
    client = Client(sink.port, ["/iloco/pose"], hang_up_after=5)
    client.start()
    _subscribed(sink, client)
    stayer = Client(sink.port, ["/iloco/pose"])
    stayer.start()
    _wait(lambda: stayer.subscribed.is_set())
    time.sleep(0.2)  # let the server register the second subscription

    def pace(k, est):
        if est is not None:
            time.sleep(0.01)  # the first client leaves while poses still flow

    odometry, group = run_session([sink], n_frames=30, on_update=pace)
    assert not group.failures
    client.join(5)
    _wait(lambda: len(stayer.messages["/iloco/pose"]) == 30)
    stayer.stop.set()
    stayer.join(5)
    assert client.error is None and stayer.error is None
    assert len(client.messages["/iloco/pose"]) == 5
