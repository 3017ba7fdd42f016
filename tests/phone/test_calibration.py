"""Depth shape and intrinsics reference, which the app does not send."""

from __future__ import annotations

import logging

import pytest

from iloco.phone.calibration import CalibrationError, depth_shape, picture_intrinsics


def test_depth_shapes_of_the_app():
    assert depth_shape(115_200, 1920, 1080) == (180, 320)
    assert depth_shape(98_304, 1920, 1440) == (192, 256)
    assert depth_shape(115_200, 640, 360) == (180, 320)
    for bad in (0, 1, 115_201, 98_304 + 2):
        with pytest.raises(CalibrationError):
            depth_shape(bad, 1920, 1080)
    with pytest.raises(CalibrationError):
        depth_shape(115_200, 1920, 1440)  # a 16:9 map with a 4:3 picture


def test_intrinsics_relative_to_1920_wide():
    k, warning = picture_intrinsics((1500.0, 1500.0, 959.5, 539.5), 320, 180)
    assert warning is None
    assert (k.width, k.height) == (320, 180)
    assert k.fx == pytest.approx(250.0)
    assert k.cx == pytest.approx(159.5) and k.cy == pytest.approx(89.5)
    k, _ = picture_intrinsics((1500.0, 1500.0, 959.5, 719.5), 256, 192)
    assert k.fy == pytest.approx(200.0) and k.cy == pytest.approx(95.5)


def test_intrinsics_of_another_reference_are_detected(caplog):
    # Intrinsics relative to 1280x720: cx near 640, not 960.
    k, warning = picture_intrinsics((1000.0, 1000.0, 640.0, 360.0), 320, 180)
    assert warning and "2 cx" in warning
    assert k.fx == pytest.approx(1000.0 * 320 / 1280)
    assert k.cx == pytest.approx(640.5 * 320 / 1280 - 0.5)


@pytest.mark.parametrize("values", [(0, 1, 2, 3), (float("nan"), 1, 2, 3), (1, 1, -5, 3)])
def test_bad_intrinsics(values):
    with pytest.raises(CalibrationError):
        picture_intrinsics(values, 320, 180)
    logging.getLogger().info("ok")
