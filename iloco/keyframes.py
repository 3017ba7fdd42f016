"""The keyframe store: every pose-graph keyframe of the session, outliving the smoother's window.

Local mapping, loop closing, relocalisation, saved maps and the dense map all need the
keyframes of the whole session, long after the fixed-lag smoother has marginalised them.
:class:`iloco.slam.Slam` adds one :class:`Keyframe` per pose-graph keyframe: its index (the
graph's key) and times, its features as the front end handed them out
(:class:`iloco.estimates.KeyframeSnapshot`: keypoints, ORB descriptors, 3D points in its
camera), the keyframes it was measured against (covisibility), and its pictures.

**Pose.** A keyframe's pose is read from the pose graph when asked (``pose_of``), so it is
always the optimised one, however often the graph moves, at no cost per optimisation.

**Cost.** Features stay in memory (64 kB for 1000 ORB features with their points); the
pictures go to disk (:class:`KeyframeImages`: colour as PNG, depth and confidence as they
are, written on a worker thread, so the tracker never waits on the disk) and come back, the
same to the bit, when asked. :meth:`KeyframeStore.cost` says what the session holds.
"""

from __future__ import annotations

import logging
import queue
import shutil
import tempfile
import threading
import weakref
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from iloco.estimates import KeyframeSnapshot
from iloco.types import Intrinsics, RgbdFrame

FloatArray = NDArray[np.float64]
log = logging.getLogger("iloco.keyframes")


@dataclass(eq=False)
class Keyframe:
    """One pose-graph keyframe.

    ``t``: capture time on the IMU clock (the graph's time); ``stamp``: the frame's stamp as
    it came (what the front end's references name); ``T_world_from_cam_online``: the pose
    when it was made (the optimised one is :meth:`KeyframeStore.pose`); features in the
    working picture's pixels (intrinsics ``K``), empty for a keyframe the front end did not
    make (the smoother's own spacing) or one without features (depth ICP).
    """

    index: int
    t: float
    stamp: float
    T_world_from_cam_online: FloatArray
    K: Intrinsics | None = None
    keypoints: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    descriptors: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 32), np.uint8))
    points_cam: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    #: Keyframes this one was measured against or measured from (indices).
    covisible: set[int] = field(default_factory=set)
    #: Whether its pictures are in the image store.
    has_images: bool = False

    @property
    def has_features(self) -> bool:
        return len(self.keypoints) > 0

    def nbytes(self) -> int:
        """Memory held by its arrays."""
        arrays = (self.keypoints, self.descriptors, self.points_cam, self.T_world_from_cam_online)
        return int(sum(a.nbytes for a in arrays))


@dataclass(frozen=True)
class GraphMoved:
    """The pose graph moved after a loop: from the solution of keyframe ``solution_of`` on,
    the keyframes' poses (:meth:`KeyframeStore.pose`) are new; ``loops``: accepted so far;
    ``max_shift_m``: the largest move of a keyframe position."""

    solution_of: int
    loops: int
    max_shift_m: float


class KeyframeImages:
    """Keyframes' pictures on disk, written by a worker thread, read back on demand.

    ``folder``: where (None: a temporary folder, made at the first picture and removed by
    :meth:`close` or when the store goes). A picture asked for before its write is done comes
    from the write queue, so a read never misses. ``png_level``: the colour's PNG compression
    (0-9: 1 costs a few ms a picture on the writer thread and halves a photo's size).
    ``max_width``: wider colour is kept shrunk to this width (as the VO's working picture
    is, and with intrinsics to match; 0: as it came): a phone's 1920x1440 picture would cost
    9x the disk and the writer's time for detail no later part uses.
    """

    def __init__(
        self, folder: str | Path | None = None, png_level: int = 1, max_width: int = 640
    ) -> None:
        self._folder = None if folder is None else Path(folder)
        self.png_level = int(png_level)
        self.max_width = int(max_width)
        self._pending: dict[int, RgbdFrame] = {}
        self._lock = threading.Lock()
        self._queue: queue.Queue[int | None] = queue.Queue()
        self._thread: threading.Thread | None = None  # started by the first picture
        self._made = False
        self.bytes_written = 0
        #: Keyframes whose pictures could not be written (a full disk), with the reason:
        #: dropped, so that memory stays bounded, and said so when asked for.
        self.failed: dict[int, str] = {}

    @property
    def folder(self) -> Path:
        """Where the pictures are (a temporary folder is made when first needed)."""
        if self._folder is None:
            self._folder = Path(tempfile.mkdtemp(prefix="iloco-keyframes-"))
            self._cleanup = weakref.finalize(self, shutil.rmtree, self._folder, True)
        elif not self._made:
            self._folder.mkdir(parents=True, exist_ok=True)
        self._made = True
        return self._folder

    def path(self, index: int) -> Path:
        return self.folder / f"keyframe-{index:06d}.npz"

    def put(self, index: int, frame: RgbdFrame) -> None:
        """Queue ``frame``'s pictures for writing (returns at once)."""
        with self._lock:
            self._pending[index] = frame
        if self._thread is None:
            self._thread = threading.Thread(
                target=self._write_loop, name="iloco-keyframe-images", daemon=True
            )
            self._thread.start()
        self._queue.put(index)

    def get(self, index: int) -> RgbdFrame:
        """The keyframe's pictures (and time and intrinsics) as kept: as they came, the colour
        shrunk to ``max_width``. KeyError when they could not be written."""
        with self._lock:
            frame = self._pending.get(index)
        if frame is not None:
            colour, K = self._shrunk(frame)
            return RgbdFrame(frame.t, K, colour, frame.depth, frame.confidence)
        if index in self.failed:
            raise KeyError(
                f"keyframe {index}: its pictures could not be written: {self.failed[index]}"
            )
        with np.load(self.path(index)) as data:
            return frame_from_pictures(data)

    def flush(self) -> None:
        """Wait until every queued picture is on disk."""
        self._queue.join()

    def close(self) -> None:
        """Write what is queued, stop the writer, remove a temporary folder."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        cleanup = getattr(self, "_cleanup", None)
        if cleanup is not None:
            cleanup()

    def _write_loop(self) -> None:
        while True:
            index = self._queue.get()
            try:
                if index is None:
                    return
                with self._lock:
                    frame = self._pending.get(index)
                if frame is not None:
                    self._write(index, frame)
            except OSError as err:  # a full disk must not stop the SLAM, nor fill the memory
                self.failed[index] = str(err)
                log.warning("keyframe %s: its pictures could not be written: %s", index, err)
            finally:
                if index is not None:
                    with self._lock:
                        self._pending.pop(index, None)
                self._queue.task_done()

    def _shrunk(self, frame: RgbdFrame) -> tuple[np.ndarray | None, Intrinsics]:
        """The colour as kept (at most ``max_width`` wide) and its intrinsics."""
        colour, K = frame.colour, frame.intrinsics
        if colour is not None and 0 < self.max_width < colour.shape[1]:
            w = self.max_width
            h = int(round(colour.shape[0] * w / colour.shape[1]))
            colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_AREA)
            K = K.scaled(w, h)
        return colour, K

    def _write(self, index: int, frame: RgbdFrame) -> None:
        colour, K = self._shrunk(frame)
        shrunk = RgbdFrame(frame.t, K, colour, frame.depth, frame.confidence)
        path = self.path(index)
        partial = path.with_suffix(".partial.npz")
        np.savez(partial, **picture_arrays(shrunk, self.png_level))
        partial.replace(path)
        self.bytes_written += path.stat().st_size


def picture_arrays(
    frame: RgbdFrame, png_level: int = 1, depth_dtype: type = np.float32
) -> dict[str, np.ndarray]:
    """A frame's pictures as the keyframe store (and a saved map) keeps them: colour as
    PNG, depth (as ``depth_dtype``; a saved map's is float16, the app's own precision) and
    confidence, its time and intrinsics (arrays for ``np.savez``)."""
    K = frame.intrinsics
    arrays: dict[str, np.ndarray] = {
        "t": np.array(frame.t),
        "intrinsics": np.array([K.fx, K.fy, K.cx, K.cy, K.width, K.height], dtype=float),
    }
    if frame.colour is not None:
        level = [cv2.IMWRITE_PNG_COMPRESSION, png_level]
        ok, png = cv2.imencode(".png", np.ascontiguousarray(frame.colour[:, :, ::-1]), level)
        if not ok:
            raise OSError("PNG encoding of the colour failed")
        arrays["colour_png"] = png.reshape(-1)
    if frame.depth is not None:
        arrays["depth"] = np.asarray(frame.depth).astype(depth_dtype, copy=False)
    if frame.confidence is not None:
        arrays["confidence"] = np.asarray(frame.confidence)
    return arrays


def frame_from_pictures(data) -> RgbdFrame:
    """The frame :func:`picture_arrays` kept (``data``: what ``np.load`` gives of them)."""
    k = data["intrinsics"]
    colour = None
    if "colour_png" in data:
        colour = cv2.imdecode(data["colour_png"], cv2.IMREAD_UNCHANGED)[:, :, ::-1].copy()
    return RgbdFrame(
        t=float(data["t"]),
        intrinsics=Intrinsics(*[float(v) for v in k[:4]], int(k[4]), int(k[5])),
        colour=colour,
        depth=data["depth"].astype(np.float32, copy=False) if "depth" in data else None,
        confidence=data["confidence"] if "confidence" in data else None,
    )


class KeyframeStore:
    """Every pose-graph keyframe of the session (see the module docstring).

    ``pose_of(index)``: the optimised ``T_world_from_cam`` of a keyframe, or None when the
    graph does not hold it (yet); ``images``: where the pictures go (None: not kept).
    """

    def __init__(
        self,
        pose_of: Callable[[int], FloatArray | None] | None = None,
        images: KeyframeImages | None = None,
    ) -> None:
        self._pose_of = pose_of
        self.images = images
        self._keyframes: list[Keyframe] = []
        self._by_stamp: dict[float, int] = {}
        #: "graph moved" events (a loop moved the pose graph, so every :meth:`pose` may have
        #: changed), in order: what the dense map follows.
        self.moves: list[GraphMoved] = []
        self._listeners: list[Callable[[GraphMoved], None]] = []

    def __len__(self) -> int:
        return len(self._keyframes)

    def __iter__(self) -> Iterator[Keyframe]:
        return iter(self._keyframes)

    def __getitem__(self, index: int) -> Keyframe:
        kf = self._keyframes[index]  # indices are consecutive from 0, as the graph's keys
        assert kf.index == index
        return kf

    def add(
        self,
        index: int,
        t: float,
        stamp: float,
        T_world_from_cam: FloatArray,
        frame: RgbdFrame | None = None,
        snapshot: KeyframeSnapshot | None = None,
        measured_from: Iterable[float] = (),
    ) -> Keyframe:
        """Keep keyframe ``index`` (the next one), made from the frame stamped ``stamp``;
        ``frame``: its pictures (the snapshot's when None; none kept without either);
        ``measured_from``: the stamps of the frames its measurements started from (the front
        end's reference and anchors)."""
        if index != len(self._keyframes):
            raise ValueError(f"keyframe {index} added after {len(self._keyframes) - 1}")
        kf = Keyframe(index, float(t), float(stamp), np.array(T_world_from_cam, dtype=float))
        if frame is None and snapshot is not None:
            frame = snapshot.frame
        if snapshot is not None:
            kf.K = snapshot.K
            kf.keypoints = np.array(snapshot.keypoints, dtype=np.float32).reshape(-1, 2)
            kf.descriptors = np.array(snapshot.descriptors, dtype=np.uint8).reshape(-1, 32)
            kf.points_cam = np.array(snapshot.points_cam, dtype=float).reshape(-1, 3)
        for stamp in measured_from:
            other = self._by_stamp.get(float(stamp))
            if other is not None and other != index:
                kf.covisible.add(other)
                self._keyframes[other].covisible.add(index)
        if self.images is not None and frame is not None:
            self.images.put(index, frame)
            kf.has_images = True
        self._keyframes.append(kf)
        self._by_stamp[kf.stamp] = index
        return kf

    def by_stamp(self, stamp: float) -> Keyframe | None:
        """The keyframe made from the frame stamped ``stamp``, if any."""
        index = self._by_stamp.get(float(stamp))
        return None if index is None else self._keyframes[index]

    def pose(self, index: int) -> FloatArray:
        """Keyframe ``index``'s ``T_world_from_cam``: optimised when the graph holds it."""
        T = self._pose_of(index) if self._pose_of is not None else None
        return self._keyframes[index].T_world_from_cam_online if T is None else T

    def on_graph_moved(self, listener: Callable[[GraphMoved], None]) -> None:
        """Call ``listener`` (on the Slam's thread) with each "graph moved" event."""
        self._listeners.append(listener)

    def graph_moved(self, event: GraphMoved) -> None:
        """HOOK (loop closing): the pose graph moved; listeners are told."""
        self.moves.append(event)
        for listener in self._listeners:
            try:
                listener(event)
            except Exception:  # a listener's trouble must not stop the SLAM
                log.exception("a graph-moved listener failed")

    def pose_online(self, index: int) -> FloatArray:
        """Keyframe ``index``'s ``T_world_from_cam`` when it was made: the odometry's, which
        later loops do not move (what relative motions between keyframes are read from)."""
        return self._keyframes[index].T_world_from_cam_online

    def frame(self, index: int) -> RgbdFrame:
        """Keyframe ``index``'s pictures, read again."""
        kf = self._keyframes[index]
        if not kf.has_images or self.images is None:
            raise KeyError(f"keyframe {index}: its pictures were not kept")
        return self.images.get(index)

    def cost(self) -> dict:
        """What the store holds: keyframes, memory (bytes), and pictures on disk (bytes)."""
        memory = sum(kf.nbytes() for kf in self._keyframes)
        disk = self.images.bytes_written if self.images is not None else 0
        n = len(self._keyframes)
        return {
            "keyframes": n,
            "memory_bytes": int(memory),
            "disk_bytes": int(disk),
            "pictures_not_written": len(self.images.failed) if self.images is not None else 0,
            "memory_bytes_per_keyframe": memory / n if n else None,
            "disk_bytes_per_keyframe": disk / n if n else None,
        }

    def close(self) -> None:
        """Release the pictures' writer (and a temporary folder of them)."""
        if self.images is not None:
            self.images.close()
