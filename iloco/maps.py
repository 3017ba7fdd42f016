"""Saved maps: a session's keyframes (features, pictures, optimised poses) in one file, for a
later session to relocalise into and extend (``iloco run --save-map`` / ``--load-map``).

The file is a ZIP archive (``docs/formats.md``, "Saved maps"):

- ``header.json``: ``format`` ("iloco-map"), ``version`` (:data:`MAP_VERSION`), the iloco
  that wrote it, when, the vocabulary's id, and one entry per session that made keyframes;
- ``keyframes.npz``: per keyframe its session, times, ``T_map_from_cam`` (the optimised pose
  in the map's frame, OpenCV axes), intrinsics, and its features concatenated (offsets);
- ``pictures/keyframe-NNNNNN.npz``: its pictures as the keyframe store keeps them
  (:func:`iloco.keyframes.picture_arrays`; depth as float16, the app's own precision),
  read when asked.

A file this module cannot use (missing, truncated, another version, not a map) raises
:class:`MapError` with one line that says which and why; ``iloco run`` then goes on without
the map, and says so.
"""

from __future__ import annotations

import io
import json
import os
import time
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco import __version__
from iloco.keyframes import frame_from_pictures, picture_arrays
from iloco.types import Intrinsics, RgbdFrame

FloatArray = NDArray[np.float64]

MAP_FORMAT = "iloco-map"
MAP_VERSION = 1
_HEADER = "header.json"
_KEYFRAMES = "keyframes.npz"


class MapError(ValueError):
    """A map file that cannot be used: the message is one line, file and reason."""


@dataclass(eq=False)
class MapKeyframe:
    """One keyframe of a saved map (``index``: its key in the map; ``session``: which of the
    map's sessions made it)."""

    index: int
    session: int
    t: float
    stamp: float
    T_map_from_cam: FloatArray
    K: Intrinsics | None
    keypoints: NDArray[np.float32]
    descriptors: NDArray[np.uint8]
    points_cam: FloatArray
    pictures: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def has_features(self) -> bool:
        return len(self.keypoints) > 0


@dataclass(eq=False)
class SavedMap:
    """Keyframes and their sessions; ``path``: the file it was read from (pictures are
    read from it when asked), None for one not written yet."""

    keyframes: list[MapKeyframe]
    sessions: list[dict]
    vocabulary: str | None = None
    header: dict = field(default_factory=dict)
    path: Path | None = None

    def frame(self, index: int) -> RgbdFrame:
        """Keyframe ``index``'s pictures (MapError when the file cannot give them)."""
        kf = self.keyframes[index]
        if kf.pictures is not None:
            return frame_from_pictures(kf.pictures)
        if self.path is None:
            raise MapError(f"keyframe {index} of the map has no pictures")
        name = _picture_name(kf.index)
        try:
            with zipfile.ZipFile(self.path) as z, z.open(name) as f:
                with np.load(io.BytesIO(f.read())) as data:
                    return frame_from_pictures(data)
        except KeyError:
            raise MapError(f"{self.path}: keyframe {kf.index} has no pictures") from None
        except (zipfile.BadZipFile, OSError, ValueError) as err:
            raise MapError(f"{self.path}: keyframe {kf.index}'s pictures: {err}") from None


def _picture_name(index: int) -> str:
    return f"pictures/keyframe-{int(index):06d}.npz"


def write_map(path: str | Path, saved: SavedMap) -> Path:
    """Write ``saved`` to ``path`` (atomically: a half-written map never replaces a good
    one). Pictures come from each keyframe's ``pictures`` or, for keyframes read from a
    map, from that map's file."""
    path = Path(path)
    kfs = saved.keyframes
    counts = np.array([len(k.keypoints) for k in kfs], dtype=np.int64)
    nan_k = [np.nan] * 6
    arrays = {
        "index": np.array([k.index for k in kfs], dtype=np.int64),
        "session": np.array([k.session for k in kfs], dtype=np.int64),
        "t": np.array([k.t for k in kfs], dtype=float),
        "stamp": np.array([k.stamp for k in kfs], dtype=float),
        "T_map_from_cam": np.array([k.T_map_from_cam for k in kfs], dtype=float).reshape(-1, 4, 4),
        "intrinsics": np.array(
            [
                nan_k if k.K is None else [k.K.fx, k.K.fy, k.K.cx, k.K.cy, k.K.width, k.K.height]
                for k in kfs
            ],
            dtype=float,
        ).reshape(-1, 6),  # fmt: skip
        "feature_offsets": np.concatenate([[0], np.cumsum(counts)]),
        "keypoints": _stack([k.keypoints for k in kfs], (0, 2), np.float32),
        "descriptors": _stack([k.descriptors for k in kfs], (0, 32), np.uint8),
        "points_cam": _stack([k.points_cam for k in kfs], (0, 3), np.float32),
    }
    header = {
        "format": MAP_FORMAT,
        "version": MAP_VERSION,
        "iloco": __version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "vocabulary": saved.vocabulary,
        "keyframes": len(kfs),
        "sessions": saved.sessions,
    }
    partial = path.with_name(f".{path.name}.{os.getpid()}.partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    source = zipfile.ZipFile(saved.path) if saved.path is not None else None
    try:
        old = set(source.namelist()) if source is not None else set()
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr(_HEADER, json.dumps(header, indent=1))
            z.writestr(_KEYFRAMES, _npz_bytes(arrays))
            for kf in kfs:
                name = _picture_name(kf.index)
                if kf.pictures is not None:
                    z.writestr(name, _npz_bytes(kf.pictures))
                elif name in old:  # a keyframe of the map this one extends: copied as it is
                    z.writestr(name, source.read(name))
    except (zipfile.BadZipFile, OSError) as err:
        partial.unlink(missing_ok=True)
        raise MapError(f"{saved.path}: its pictures could not be copied ({err})") from None
    finally:
        if source is not None:
            source.close()
    partial.replace(path)
    return path


def read_map(path: str | Path) -> SavedMap:
    """The map at ``path`` (its pictures are read when asked); MapError when it is missing,
    truncated or corrupt, another format or another version."""
    path = Path(path)
    if not path.is_file():
        raise MapError(f"{path}: no such map file")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            if _HEADER not in names or _KEYFRAMES not in names:
                raise MapError(f"{path}: not an iloco map (no {_HEADER} and {_KEYFRAMES})")
            header = _header(path, z.read(_HEADER))
            with np.load(io.BytesIO(z.read(_KEYFRAMES))) as data:
                arrays = {k: data[k] for k in data.files}
    except zipfile.BadZipFile as err:
        raise MapError(f"{path}: not an iloco map, or a truncated one ({err})") from None
    except (OSError, ValueError, EOFError) as err:
        if isinstance(err, MapError):
            raise
        raise MapError(f"{path}: a corrupt map ({err})") from None
    return SavedMap(
        _keyframes(path, arrays, header["keyframes"]),
        list(header.get("sessions", [])),
        header.get("vocabulary"),
        header,
        path,
    )


def _header(path: Path, raw: bytes) -> dict:
    try:
        header = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise MapError(f"{path}: a corrupt map header ({err})") from None
    if not isinstance(header, dict) or header.get("format") != MAP_FORMAT:
        raise MapError(f"{path}: not an iloco map (format {header.get('format')!r})")
    version = header.get("version")
    if version != MAP_VERSION:
        raise MapError(
            f"{path}: map format version {version}; iloco {__version__} reads version "
            f"{MAP_VERSION} (rebuild the map with this iloco: iloco run SOURCE --save-map MAP)"
        )
    if not isinstance(header.get("keyframes"), int):
        raise MapError(f"{path}: a corrupt map header (no keyframe count)")
    return header


def _keyframes(path: Path, a: dict[str, np.ndarray], n: int) -> list[MapKeyframe]:
    need = ("index", "session", "t", "stamp", "T_map_from_cam", "intrinsics",
            "feature_offsets", "keypoints", "descriptors", "points_cam")  # fmt: skip
    missing = [k for k in need if k not in a]
    if missing:
        raise MapError(f"{path}: a corrupt map (no {', '.join(missing)})")
    off = a["feature_offsets"]
    shapes_ok = (
        all(len(a[k]) == n for k in ("index", "session", "t", "stamp", "T_map_from_cam"))
        and a["T_map_from_cam"].shape[1:] == (4, 4)
        and a["intrinsics"].shape == (n, 6)
        and off.shape == (n + 1,)
        and off[0] == 0
        and np.all(np.diff(off) >= 0)
        and len(a["keypoints"]) == len(a["descriptors"]) == len(a["points_cam"]) == off[-1]
    )
    if not shapes_ok or not np.all(np.isfinite(a["T_map_from_cam"])):
        raise MapError(f"{path}: a corrupt map (keyframe arrays do not agree with {n} keyframes)")
    out = []
    for i in range(n):
        k = a["intrinsics"][i]
        K = None if np.isnan(k[0]) else Intrinsics(*[float(v) for v in k[:4]], int(k[4]), int(k[5]))
        s = slice(int(off[i]), int(off[i + 1]))
        out.append(
            MapKeyframe(
                int(a["index"][i]),
                int(a["session"][i]),
                float(a["t"][i]),
                float(a["stamp"][i]),
                a["T_map_from_cam"][i].copy(),
                K,
                a["keypoints"][s].astype(np.float32),
                a["descriptors"][s].astype(np.uint8),
                a["points_cam"][s].astype(float),
            )  # fmt: skip
        )
    return out


def _stack(parts: Iterable[np.ndarray], empty: tuple[int, int], dtype) -> np.ndarray:
    parts = [np.asarray(p, dtype=dtype).reshape(-1, empty[1]) for p in parts]
    return np.concatenate(parts) if parts else np.zeros(empty, dtype=dtype)


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def session_map(
    store,
    session: dict,
    vocabulary: str | None = None,
    previous: SavedMap | None = None,
    T_map_from_session: FloatArray | None = None,
) -> SavedMap:
    """The map after a session: ``previous``'s keyframes (if any), then those of ``store``
    (a :class:`~iloco.keyframes.KeyframeStore`, its optimised poses moved into the map's
    frame by ``T_map_from_session`` where the session relocalised into it; else in a frame
    of its own, ``session["in_map_frame"]`` False). ``session``: what the header says of it
    (name, source)."""
    kfs = list(previous.keyframes) if previous is not None else []
    sessions = list(previous.sessions) if previous is not None else []
    first = len(sessions) == 0
    in_map = first or T_map_from_session is not None
    T = np.eye(4) if T_map_from_session is None else np.asarray(T_map_from_session, float)
    number = len(sessions)
    start = max((k.index for k in kfs), default=-1) + 1
    made = 0
    for kf in store:
        pictures = None
        if kf.has_images:
            try:
                pictures = picture_arrays(store.frame(kf.index), depth_dtype=np.float16)
            except KeyError:  # its pictures could not be written: features only
                pictures = None
        kfs.append(
            MapKeyframe(
                start + made,
                number,
                kf.t,
                kf.stamp,
                T @ store.pose(kf.index),
                kf.K,
                kf.keypoints,
                kf.descriptors,
                kf.points_cam,
                pictures,
            )  # fmt: skip
        )
        made += 1
    entry = {**session, "session": number, "keyframes": made, "in_map_frame": bool(in_map)}
    if not first:
        entry["T_map_from_session"] = T.round(9).tolist() if in_map else None
    sessions.append(entry)
    vocab = previous.vocabulary if previous is not None and previous.vocabulary else vocabulary
    return SavedMap(kfs, sessions, vocab, path=previous.path if previous is not None else None)
