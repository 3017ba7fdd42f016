"""Saved maps: written and read back to the bit, and every kind of bad file refused with a
one-line error."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from iloco.geometry import make_pose, so3_exp
from iloco.keyframes import picture_arrays
from iloco.maps import MAP_VERSION, MapError, MapKeyframe, SavedMap, read_map, write_map
from iloco.types import Intrinsics, RgbdFrame

K = Intrinsics(500.0, 500.0, 159.5, 89.5, 320, 180)


def _map(n: int = 4) -> SavedMap:
    rng = np.random.default_rng(0)
    kfs = []
    for i in range(n):
        m = 0 if i == 2 else 50 + i  # one keyframe without features (the smoother's own)
        depth = rng.uniform(0.5, 4.0, (180, 320)).astype(np.float32)
        depth[:5] = np.nan
        colour = rng.integers(0, 255, (180, 320, 3), dtype=np.uint8)
        frame = RgbdFrame(10.0 + i, K, colour, depth, np.full(depth.shape, 2, np.uint8))
        kfs.append(
            MapKeyframe(
                index=i,
                session=0,
                t=10.0 + i,
                stamp=10.03 + i,
                T_map_from_cam=make_pose(so3_exp([0.0, 0.1 * i, 0.0]), [0.5 * i, 0.0, 1.4]),
                K=K if m else None,
                keypoints=rng.uniform(0, 300, (m, 2)).astype(np.float32),
                descriptors=rng.integers(0, 255, (m, 32), dtype=np.uint8),
                points_cam=rng.normal(0, 1, (m, 3)).astype(np.float32).astype(float),
                pictures=picture_arrays(frame) if i != 3 else None,
            )  # fmt: skip
        )
    return SavedMap(kfs, [{"name": "s0", "in_map_frame": True}], vocabulary="0fda8401aea0d9f4")


def test_a_map_reads_back_as_written(tmp_path) -> None:
    saved = _map()
    path = write_map(tmp_path / "room.ilocomap", saved)
    back = read_map(path)
    assert back.vocabulary == saved.vocabulary and back.sessions == saved.sessions
    assert back.header["version"] == MAP_VERSION and len(back.keyframes) == 4
    for a, b in zip(saved.keyframes, back.keyframes, strict=True):
        assert (a.index, a.session, a.t, a.stamp, a.K) == (b.index, b.session, b.t, b.stamp, b.K)
        np.testing.assert_array_equal(a.T_map_from_cam, b.T_map_from_cam)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        np.testing.assert_allclose(a.points_cam, b.points_cam, rtol=1e-7)
    for i in (0, 1, 2):
        want, got = saved.frame(i), back.frame(i)
        np.testing.assert_array_equal(want.colour, got.colour)
        np.testing.assert_array_equal(want.depth, got.depth)
        assert got.intrinsics == K
    with pytest.raises(MapError, match="no pictures"):
        back.frame(3)
    # Written again from the read map: the pictures come from the first file.
    again = read_map(write_map(tmp_path / "again.ilocomap", back))
    np.testing.assert_array_equal(again.frame(1).depth, saved.frame(1).depth)


def test_a_truncated_map_is_refused_in_one_line(tmp_path) -> None:
    path = write_map(tmp_path / "m.ilocomap", _map())
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 100, 30):
        bad = tmp_path / f"cut{cut}.ilocomap"
        bad.write_bytes(data[:cut])
        with pytest.raises(MapError) as err:
            read_map(bad)
        assert "\n" not in str(err.value) and str(bad) in str(err.value)


def test_random_bytes_another_version_and_no_file_are_refused(tmp_path) -> None:
    junk = tmp_path / "junk.ilocomap"
    junk.write_bytes(np.random.default_rng(1).integers(0, 255, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(MapError, match="not an iloco map"):
        read_map(junk)
    with pytest.raises(MapError, match="no such map file"):
        read_map(tmp_path / "nowhere.ilocomap")
    path = write_map(tmp_path / "m.ilocomap", _map())
    newer = tmp_path / "newer.ilocomap"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(newer, "w") as dst:
        for item in src.infolist():
            raw = src.read(item)
            if item.filename == "header.json":
                header = json.loads(raw)
                header["version"] = MAP_VERSION + 1
                raw = json.dumps(header).encode()
            dst.writestr(item, raw)
    with pytest.raises(MapError, match=f"version {MAP_VERSION + 1}; .* reads version"):
        read_map(newer)
    other = tmp_path / "other.zip"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("readme.txt", "hello")
    with pytest.raises(MapError, match="not an iloco map"):
        read_map(other)


def test_a_map_with_flipped_bytes_is_refused(tmp_path) -> None:
    path = write_map(tmp_path / "m.ilocomap", _map())
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("keyframes.npz")
    middle = info.header_offset + 60 + info.compress_size // 2
    data[middle : middle + 8] = bytes(8)
    bad = tmp_path / "flipped.ilocomap"
    bad.write_bytes(bytes(data))
    with pytest.raises(MapError):
        read_map(bad)
