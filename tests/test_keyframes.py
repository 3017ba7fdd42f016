"""The keyframe store: records that outlive the smoother, poses read from the graph, covisibility
from the front end's measurements, and pictures that go to disk and come back exactly."""

import numpy as np
import pytest

from iloco.estimates import KeyframeSnapshot
from iloco.keyframes import KeyframeImages, KeyframeStore
from iloco.types import Intrinsics, RgbdFrame

K = Intrinsics(500.0, 500.0, 319.5, 179.5, 640, 360)


def frame(t: float, seed: int) -> RgbdFrame:
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 4.0, (180, 320)).astype(np.float32)
    depth[0, :10] = np.nan
    return RgbdFrame(
        t,
        K,
        rng.integers(0, 255, (360, 640, 3), dtype=np.uint8),
        depth,
        rng.integers(0, 3, (180, 320), dtype=np.uint8),
    )


def snapshot(f: RgbdFrame, n: int = 1000) -> KeyframeSnapshot:
    rng = np.random.default_rng(int(f.t * 100))
    return KeyframeSnapshot(
        f.t,
        np.eye(4),
        f,
        K,
        rng.uniform(0, 640, (n, 2)).astype(np.float32),
        rng.integers(0, 255, (n, 32), dtype=np.uint8),
        rng.normal(size=(n, 3)),
    )


def test_pictures_go_to_disk_and_come_back_exactly(tmp_path):
    images = KeyframeImages(tmp_path / "kf")
    frames = [frame(0.1 * k, k) for k in range(3)]
    for k, f in enumerate(frames):
        images.put(k, f)
    images.flush()
    assert sorted(p.name for p in (tmp_path / "kf").iterdir()) == [
        "keyframe-000000.npz",
        "keyframe-000001.npz",
        "keyframe-000002.npz",
    ]
    for k, f in enumerate(frames):
        back = images.get(k)
        assert back.t == f.t and back.intrinsics == f.intrinsics
        np.testing.assert_array_equal(back.colour, f.colour)
        np.testing.assert_array_equal(back.depth, f.depth)  # NaN where there is none
        np.testing.assert_array_equal(back.confidence, f.confidence)
    images.close()
    assert (tmp_path / "kf").exists()  # a folder it was given is the caller's


def test_a_phones_wide_colour_is_kept_at_the_working_width_with_its_intrinsics(tmp_path):
    wide_K = Intrinsics(1400.0, 1400.0, 959.5, 719.5, 1920, 1440)
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.5, 4.0, (192, 256)).astype(np.float32)
    wide = RgbdFrame(1.0, wide_K, rng.integers(0, 255, (1440, 1920, 3), np.uint8), depth)
    images = KeyframeImages(tmp_path, max_width=640)
    images.put(0, wide)
    pending = images.get(0)  # before its write: as it will be kept
    images.flush()
    back = images.get(0)
    assert pending.intrinsics == back.intrinsics
    np.testing.assert_array_equal(pending.colour, back.colour)
    assert back.colour.shape == (480, 640, 3) and back.intrinsics == wide_K.scaled(640, 480)
    assert back.depth_intrinsics == wide.depth_intrinsics  # the same camera, either way
    np.testing.assert_array_equal(back.depth, depth)
    images.close()


def test_a_full_disk_loses_the_pictures_not_the_run_nor_the_memory(tmp_path, monkeypatch):
    images = KeyframeImages(tmp_path)

    def full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    images.put(0, frame(0.0, 0))
    images.flush()
    assert images._pending == {} and 0 in images.failed  # dropped: memory stays bounded
    with pytest.raises(KeyError, match="No space left"):
        images.get(0)
    monkeypatch.undo()
    images.put(1, frame(0.1, 1))  # the disk has room again: the next ones are kept
    images.flush()
    assert images.get(1).t == 0.1
    images.close()


def test_a_temporary_folder_goes_when_the_store_closes():
    images = KeyframeImages()
    images.put(0, frame(0.0, 0))
    assert images.get(0).t == 0.0  # before or after its write: never missed
    images.flush()
    folder = images.folder
    assert (folder / "keyframe-000000.npz").exists()
    images.close()
    assert not folder.exists()


def test_records_covisibility_and_optimised_poses():
    graph = {0: np.eye(4)}
    store = KeyframeStore(pose_of=graph.get, images=None)
    f0, f1, f2 = frame(0.0, 0), frame(0.5, 1), frame(1.0, 2)
    T1 = np.eye(4)
    T1[:3, 3] = (0.3, 0.0, 0.0)
    store.add(0, 0.0, f0.t, np.eye(4), f0, snapshot(f0))
    store.add(1, 0.5, f1.t, T1, f1, snapshot(f1), measured_from=[f0.t])
    store.add(2, 1.0, f2.t, T1, None, None, measured_from=[f1.t, f0.t, 99.0])  # 99: no keyframe
    assert store[0].covisible == {1, 2} and store[1].covisible == {0, 2}
    assert store[2].covisible == {0, 1}
    assert store[1].has_features and not store[2].has_features
    assert store.by_stamp(0.5).index == 1 and store.by_stamp(0.7) is None
    np.testing.assert_array_equal(store.pose(1), T1)  # not in the graph yet: as made
    moved = T1.copy()
    moved[:3, 3] = (0.31, 0.01, 0.0)
    graph[1] = moved  # the graph optimised it
    np.testing.assert_array_equal(store.pose(1), moved)
    with pytest.raises(KeyError):
        store.frame(1)  # no image store: pictures not kept
    with pytest.raises(ValueError):
        store.add(5, 2.0, f2.t, T1)  # indices follow the graph's keys, consecutive


def test_cost_per_keyframe_is_the_features_in_memory_and_the_pictures_on_disk(tmp_path):
    store = KeyframeStore(images=KeyframeImages(tmp_path))
    for k in range(4):
        f = frame(0.5 * k, k)
        store.add(k, f.t, f.t, np.eye(4), snapshot=snapshot(f))  # pictures: the snapshot's
    store.images.flush()
    cost = store.cost()
    # 1000 x (2 float32 + 32 bytes + 3 float64) + a 4x4 pose: 64 kB of memory a keyframe.
    assert cost["memory_bytes_per_keyframe"] == 1000 * (8 + 32 + 24) + 128
    # Random colour does not compress: about 1 MB each (0.69 MB colour, 0.29 MB depth and
    # confidence); a real picture's PNG is about half its raw size.
    assert 0.9e6 < cost["disk_bytes_per_keyframe"] < 1.1e6
    np.testing.assert_array_equal(store.frame(2).colour, frame(1.0, 2).colour)
    store.close()
