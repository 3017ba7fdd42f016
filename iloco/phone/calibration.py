"""What the app leaves out of its packets: the depth map's shape and the intrinsics' frame.

The app sends ``depth_len`` bytes of float16 without a width or height, and fx, fy, cx, cy
in the pixels of the calibration's reference size (1920x1080, or 1920x1440 for 4:3), which it
does not send either. Both are inferred from the decoded picture's size, and checked.
"""

from __future__ import annotations

import math

from iloco.types import Intrinsics

#: The reference width the app's intrinsics are relative to (1920x1080 or 1920x1440).
REFERENCE_WIDTH = 1920
#: How far cx may be from half the reference width before the reference is doubted.
CX_TOLERANCE = 0.1  # of the reference width
_ASPECT_TOLERANCE = 0.02


class CalibrationError(ValueError):
    """A packet whose depth size or intrinsics fit no camera."""


def depth_shape(depth_len: int, picture_width: int, picture_height: int) -> tuple[int, int]:
    """(height, width) of a float16 depth map of ``depth_len`` bytes with the picture's aspect.

    320x180 for 16:9 (115,200 bytes), 256x192 for 4:3 (98,304 bytes), and any other size
    whose aspect matches the picture within 2 %.
    """
    if depth_len <= 0 or depth_len % 2:
        raise CalibrationError(f"depth of {depth_len} bytes is not a float16 map")
    n = depth_len // 2
    aspect = picture_width / picture_height
    w = round(math.sqrt(n * aspect))
    for width in (w - 1, w, w + 1):
        if width > 0 and n % width == 0:
            height = n // width
            if abs(width / height - aspect) <= _ASPECT_TOLERANCE * aspect:
                return height, width
    raise CalibrationError(
        f"depth of {depth_len} bytes fits no {picture_width}x{picture_height}-shaped map"
    )


def picture_intrinsics(
    values: tuple[float, float, float, float], picture_width: int, picture_height: int
) -> tuple[Intrinsics, str | None]:
    """The app's (fx, fy, cx, cy) scaled to the decoded picture, and a warning if they were odd.

    The reference is taken as 1920 wide with the picture's aspect (1920x1080 for 16:9) and
    scaled with the image corners fixed (:meth:`Intrinsics.scaled`). When cx is not near half
    of 1920, the scale is ``picture_width / (2 * cx)`` instead, and the warning says so.
    """
    fx, fy, cx, cy = (float(v) for v in values)
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0 or cx <= 0:
        raise CalibrationError(f"intrinsics {tuple(values)} are not a camera")
    ref_w = REFERENCE_WIDTH
    if abs(cx - ref_w / 2) <= CX_TOLERANCE * ref_w:
        ref_h = round(ref_w * picture_height / picture_width)
        reference = Intrinsics(fx, fy, cx, cy, ref_w, ref_h)
        return reference.scaled(picture_width, picture_height), None
    s = picture_width / (2.0 * cx)
    warning = (
        f"intrinsics cx={cx:.1f} is not near half of {REFERENCE_WIDTH}: scaling them by "
        f"width / (2 cx) = {s:.4f} instead of {picture_width / REFERENCE_WIDTH:.4f}"
    )
    scaled = Intrinsics(
        fx * s, fy * s, (cx + 0.5) * s - 0.5, (cy + 0.5) * s - 0.5, picture_width, picture_height
    )
    return scaled, warning
