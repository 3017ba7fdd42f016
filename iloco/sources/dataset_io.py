"""Reading the files of dataset folders the same way in every loader.

Text tables fail with ``file:line`` (a cut-off last line is dropped and reported, never
silently), images are read with OpenCV (imported lazily), IMU time stamps that go backwards
are sorted and counted, and two event types carry what the source stored beside the
converted values (depth in mm, CoreMotion's userAcceleration in g) so that a conversion to
MCAP can store them losslessly.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from iloco.sources.base import SourceError
from iloco.types import Event, ImuSample, Intrinsics, RgbdFrame, clean_depth

#: An interval longer than this many times the median one counts as a gap in warnings.
GAP_FACTOR = 3.0


@dataclass(frozen=True, eq=False)
class MmDepthFrame(RgbdFrame):
    """An ``RgbdFrame`` whose depth came from a uint16 millimetre map, kept as ``depth_mm``."""

    depth_mm: NDArray[np.uint16] | None = None


@dataclass(frozen=True, eq=False)
class DeviceMotionSample(ImuSample):
    """CoreMotion's fused sample; keeps userAcceleration and gravity in g as the app gave them."""

    user_acceleration_g: NDArray[np.float64] | None = None
    gravity_g: NDArray[np.float64] | None = None


def depth_frame_mm(
    t: float,
    intrinsics: Intrinsics,
    depth_mm: NDArray[np.uint16],
    colour: NDArray[np.uint8] | None = None,
    confidence: NDArray[np.uint8] | None = None,
) -> MmDepthFrame:
    """A frame from a millimetre depth map (0 = no depth), metres computed once here."""
    depth = clean_depth(depth_mm.astype(np.float32) / np.float32(1000.0))
    return MmDepthFrame(t, intrinsics, colour, depth, confidence, depth_mm=depth_mm)


def device_motion_sample(
    t: float, rotation_rate: NDArray, user_acceleration_g: NDArray, gravity_g: NDArray | None
) -> DeviceMotionSample:
    """A gravity-removed sample: kinematic acceleration = -9.80665 * userAcceleration."""
    from iloco.geometry import STANDARD_GRAVITY

    ua = np.asarray(user_acceleration_g, dtype=float)
    return DeviceMotionSample(
        t,
        rotation_rate,
        -STANDARD_GRAVITY * ua,
        True,
        user_acceleration_g=ua,
        gravity_g=None if gravity_g is None else np.asarray(gravity_g, dtype=float),
    )


def intrinsics_dict(k: Intrinsics) -> dict:
    """Intrinsics as JSON-ready metadata."""
    return {
        "fx": float(k.fx),
        "fy": float(k.fy),
        "cx": float(k.cx),
        "cy": float(k.cy),
        "width": int(k.width),
        "height": int(k.height),
    }


# --- text tables ------------------------------------------------------------------------


@dataclass
class Table:
    """Numeric rows of a text file, with the line number each row came from."""

    path: Path
    values: NDArray[np.float64]
    lines: NDArray[np.int64]
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.values.shape[0])


def data_lines(path: Path) -> list[tuple[int, str, bool]]:
    """(line number, text, ends with newline) of every non-blank line not starting with #."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            raw = f.readlines()
    except OSError as err:
        raise SourceError(f"{path}: cannot read ({err.strerror})") from None
    out = []
    for no, line in enumerate(raw, start=1):
        text = line.strip()
        if text and not text.startswith("#"):
            out.append((no, text, line.endswith("\n")))
    return out


def split_fields(text: str) -> list[str]:
    """Fields of a comma- or space-separated line."""
    return text.replace(",", " ").split()


def _is_header(fields: list[str]) -> bool:
    try:
        float(fields[0])
    except (ValueError, IndexError):
        return True
    return False


def read_table(path: Path, ncols: int) -> Table:
    """The numeric rows of a CSV or whitespace table, ``ncols`` wide.

    A first line that is not numeric is a header. A last line with the wrong number of fields
    or an unreadable number is dropped with a warning (apps leave it cut short when they stop);
    any other bad line raises :class:`SourceError` naming the file and line.
    """
    path = Path(path)
    lines = data_lines(path)
    rows: list[list[float]] = []
    numbers: list[int] = []
    warnings: list[str] = []
    where = f"{path.parent.name}/{path.name}" if path.parent.name else path.name
    for i, (no, text, _) in enumerate(lines):
        fields = split_fields(text)
        if i == 0 and _is_header(fields):
            continue
        reason = None
        if len(fields) != ncols:
            reason = f"expected {ncols} fields, found {len(fields)}"
        else:
            try:
                row = [float(x) for x in fields]
            except ValueError:
                reason = "not a number"
            else:
                if not all(np.isfinite(row)):
                    reason = "non-finite value"
        if reason is not None:
            if i == len(lines) - 1:
                warnings.append(f"{where}:{no}: last line cut short ({reason}); dropped")
                continue
            shown = text if len(text) <= 80 else text[:77] + "..."
            raise SourceError(f"{path}:{no}: {reason}: {shown!r}")
        rows.append(row)
        numbers.append(no)
    values = np.array(rows, dtype=np.float64).reshape(-1, ncols)
    return Table(path, values, np.array(numbers, dtype=np.int64), warnings)


def clean_times(table: Table, label: str, gap_factor: float = GAP_FACTOR) -> tuple[Table, dict]:
    """Rows sorted by their first column (time), exact repeats dropped, with what was found.

    Returns the cleaned table and counts: ``backwards`` (stamps earlier than the one before),
    ``duplicates`` (repeated stamps, dropped), ``gaps`` (intervals over ``gap_factor`` x median),
    ``longest_gap_s``. Each non-zero count also becomes a warning on the table.
    """
    t = table.values[:, 0]
    backwards = int(np.sum(np.diff(t) < 0)) if t.size > 1 else 0
    order = np.argsort(t, kind="stable")
    values, lines = table.values[order], table.lines[order]
    keep = np.ones(len(values), dtype=bool)
    keep[1:] = np.diff(values[:, 0]) > 0
    duplicates = int(np.sum(~keep))
    values, lines = values[keep], lines[keep]
    dt = np.diff(values[:, 0])
    median = float(np.median(dt)) if dt.size else 0.0
    gap_mask = dt > gap_factor * median if median > 0 else np.zeros(dt.shape, dtype=bool)
    counts = {
        "backwards": backwards,
        "duplicates": duplicates,
        "gaps": int(np.sum(gap_mask)),
        "longest_gap_s": float(dt[gap_mask].max()) if gap_mask.any() else 0.0,
    }
    warnings = list(table.warnings)
    name = table.path.name
    if backwards:
        warnings.append(f"{name}: {backwards} {label} time stamps go backwards; sorted")
    if duplicates:
        warnings.append(f"{name}: {duplicates} repeated {label} time stamps; dropped")
    if counts["gaps"]:
        warnings.append(
            f"{name}: {counts['gaps']} gaps in {label} over {gap_factor:g}x the median "
            f"interval (longest {counts['longest_gap_s'] * 1e3:.0f} ms)"
        )
    return Table(table.path, values, lines, warnings), counts


# --- images ------------------------------------------------------------------------------


def require_cv2():
    """OpenCV, or a SourceError that says how to install it."""
    try:
        import cv2
    except ImportError:
        raise SourceError(
            "reading dataset images needs OpenCV: pip install opencv-python-headless"
        ) from None
    return cv2


def read_image(path: Path, kind: str = "unchanged") -> np.ndarray:
    """An image file as numpy: ``unchanged`` (e.g. uint16 depth), ``rgb`` or ``grey``."""
    cv2 = require_cv2()
    flags = {
        "unchanged": cv2.IMREAD_UNCHANGED,
        "rgb": cv2.IMREAD_COLOR,
        "grey": cv2.IMREAD_GRAYSCALE,
    }
    image = cv2.imread(str(path), flags[kind])
    if image is None:
        raise SourceError(f"{path}: missing or not a readable image")
    if kind == "rgb":
        image = np.ascontiguousarray(image[:, :, ::-1])
    return image


def read_depth_mm(path: Path) -> NDArray[np.uint16]:
    """A single-channel 16-bit depth image (PNG or PGM), checked."""
    depth = read_image(path)
    if depth.ndim != 2 or depth.dtype != np.uint16:
        raise SourceError(
            f"{path}: expected a 16-bit single-channel depth image, got {depth.dtype} {depth.shape}"
        )
    return depth


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file, from its header when Pillow can read it."""
    try:
        from PIL import Image

        with Image.open(path) as im:
            return int(im.size[0]), int(im.size[1])
    except Exception:
        image = read_image(path)
        return int(image.shape[1]), int(image.shape[0])


# --- events -------------------------------------------------------------------------------


def merge_by_time(*streams: Iterable[Event]) -> Iterator[Event]:
    """Time-ordered streams merged into one time-ordered stream (frames first on ties)."""
    keyed = [((e.t, 0 if isinstance(e, RgbdFrame) else 1, e) for e in s) for s in streams]
    for _, _, event in heapq.merge(*keyed, key=lambda x: (x[0], x[1])):
        yield event


def imu_events(
    t: NDArray[np.float64], gyro: NDArray[np.float64], accel: NDArray[np.float64]
) -> Iterator[ImuSample]:
    """Raw IMU samples (specific force in m/s^2, rad/s) from arrays."""
    for i in range(t.shape[0]):
        yield ImuSample(float(t[i]), gyro[i], accel[i], False)


# --- video -------------------------------------------------------------------------------


def video_size(path: Path) -> tuple[int, int, int]:
    """(width, height, frame count or 0 when the container does not say) of a video file."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            return int(stream.width), int(stream.height), int(stream.frames or 0)
    except (av.error.FFmpegError, IndexError) as err:
        raise SourceError(f"{path}: not a readable video ({err})") from None


def video_frames(path: Path) -> Iterator[NDArray[np.uint8]]:
    """The RGB pictures of a video file (H.264 or HEVC) in presentation order."""
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for frame in container.decode(stream):
                yield frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as err:
        raise SourceError(f"{path}: video decoding failed ({err})") from None
