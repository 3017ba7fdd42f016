"""`iloco info`-style summaries of the real folders: rates, counts, durations, warnings."""

import json

import pytest

from iloco.sources.info import summarise_source
from iloco.sources.registry import open_source


def _summary(path, **options):
    summary = summarise_source(open_source(path, **options), path)
    json.dumps(summary)  # JSON-ready
    return summary


def test_stray(shared_data):
    s = _summary(shared_data("iphone-stray-16s"))
    st = s["streams"]
    assert st["depth"]["rate_hz"] == pytest.approx(60.0, abs=0.2)
    assert st["depth"]["count"] == 853 and st["depth"]["resolution"] == [256, 192]
    assert st["IMU raw"]["rate_hz"] == pytest.approx(100.0, abs=0.5)
    assert st["reference poses"]["count"] == 853
    assert s["duration_s"] == pytest.approx(15.8, abs=0.1)
    assert s["reference_trajectory"] and len(s["warnings"]) == 2


def test_ios_logger(shared_data):
    s = _summary(shared_data("iphone-arkit-imu-44s"))
    st = s["streams"]
    assert st["IMU raw"]["rate_hz"] == pytest.approx(100.0, abs=0.5)
    assert st["IMU device motion"]["count"] == 4199
    assert st["reference poses"]["rate_hz"] == pytest.approx(60.0, abs=0.5)
    assert s["duration_s"] == pytest.approx(43.7, abs=0.1)
    assert any("go backwards" in w for w in s["warnings"])


def test_scanner3d(shared_data):
    s = _summary(shared_data("iphone-3dscanner-head"))
    st = s["streams"]
    assert st["depth"]["count"] == 45 and st["colour"]["count"] == 15
    assert st["depth"]["rate_hz"] == pytest.approx(5.8, abs=0.15)
    assert st["colour"]["resolution"] == [1920, 1440]
    assert s["duration_s"] == pytest.approx(7.7, abs=0.05)


def test_euroc(shared_data):
    s = _summary(shared_data("euroc-v1_01-micro"))
    st = s["streams"]
    assert st["colour"]["rate_hz"] == pytest.approx(20.0, abs=0.01)
    assert st["IMU raw"]["rate_hz"] == pytest.approx(200.0, abs=0.5)
    assert st["reference poses"]["count"] == 2895
    assert s["duration_s"] == pytest.approx(145.4, abs=0.1)


def test_kinect(shared_data):
    s = _summary(shared_data("kinect-rgbd-5"), fx=518.0, fy=519.0, cx=325.5, cy=253.5)
    assert s["streams"]["colour"]["count"] == 5
    assert s["streams"]["colour"]["rate_hz"] == pytest.approx(30.0)
    assert s["metadata"]["timing"] == "nominal"
    assert any("depth scale not given" in w for w in s["warnings"])
