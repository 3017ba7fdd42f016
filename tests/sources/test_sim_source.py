"""``sim:SCENARIO`` opens a simulated session, rendered once and then served from the cache."""

import pytest

from iloco.sources import Source, SourceError
from iloco.sources.registry import open_source
from iloco.types import RgbdFrame


def test_sim_source_renders_once_and_caches(tmp_path, monkeypatch):
    monkeypatch.setenv("ILOCO_CACHE_DIR", str(tmp_path))
    src = open_source("sim:room-loop", duration=1.0, seed="3", blur_samples=1)
    assert isinstance(src, Source) and src.metadata["scenario"] == "room-loop"
    frames = [e for e in src.events() if isinstance(e, RgbdFrame)]
    assert len(frames) == 30 and src.reference() is not None
    files = list((tmp_path / "sim").glob("*.mcap"))
    assert len(files) == 1
    mtime = files[0].stat().st_mtime_ns
    again = open_source("sim:room-loop", duration=1.0, seed=3, blur_samples=1)
    assert again.path == files[0] and files[0].stat().st_mtime_ns == mtime  # not re-rendered


def test_sim_source_rejects_unknown_options(tmp_path, monkeypatch):
    monkeypatch.setenv("ILOCO_CACHE_DIR", str(tmp_path))
    with pytest.raises(SourceError, match="unknown option"):
        open_source("sim:room-loop", speed=3)
    with pytest.raises(SourceError, match="unknown scenario"):
        open_source("sim:moon", duration=1.0)


def test_blackouts_and_kidnaps_come_as_start_seconds_spans_from_the_command_line():
    from iloco.sources.sim import sim_options

    sim = sim_options("room-loop", blackouts="10:2", kidnaps="30:3, 50:1.5")
    assert sim.blackouts == ((10.0, 2.0),) and sim.kidnaps == ((30.0, 3.0), (50.0, 1.5))
    for bad in ("30", "30:x", "a:3"):
        with pytest.raises(SourceError, match="kidnaps takes START:SECONDS"):
            sim_options("room-loop", kidnaps=bad)
    with pytest.raises(SourceError, match="kidnap"):
        sim_options("room-loop", kidnaps="-1:3")


def test_picture_sizes_come_as_width_x_height_from_the_command_line():
    from iloco.sources.sim import sim_options

    sim = sim_options("room-loop", colour_size="480x270", depth_size="[240, 135]")
    assert sim.colour_size == (480, 270) and sim.depth_size == (240, 135)
    for bad in ("480", "480x", "0x270", "axb"):
        with pytest.raises(SourceError, match="colour_size takes WIDTHxHEIGHT"):
            sim_options("room-loop", colour_size=bad)
