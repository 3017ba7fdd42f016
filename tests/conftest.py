"""Shared fixtures: where the real recordings are, and a clear skip when they are not."""

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$ILOCO_SHARED_DATA``, else ``../shared/data`` beside the checkout."""
    env = os.environ.get("ILOCO_SHARED_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data():
    """A function giving the path of a real recording, skipping the test when it is absent."""

    def get(name: str) -> Path:
        path = shared_data_dir() / name
        if not path.exists():
            pytest.skip(
                f"real data {name!r} not found under {shared_data_dir()} "
                "(set ILOCO_SHARED_DATA or put the shared/ folder beside the checkout)"
            )
        return path

    return get


@pytest.fixture(scope="session")
def simulated(tmp_path_factory):
    """A function giving the path of a simulated session file, rendered once per test run.

    ``simulated("room-loop", duration=10.0, seed=0, timing="capture", **options)``; the same
    arguments return the same file, so tests share the (slow) rendering.
    """
    from iloco.sim.session import SimOptions, write_session

    cache: dict = {}
    folder = tmp_path_factory.mktemp("simulated")

    def get(scenario: str = "room-loop", **kwargs) -> Path:
        options = SimOptions(scenario=scenario, **kwargs)
        if options not in cache:
            path = folder / f"{scenario}-{len(cache)}.mcap"
            write_session(options, path)
            cache[options] = path
        return cache[options]

    return get


@pytest.fixture(scope="session")
def simulated_frames(simulated):
    """A function giving a simulated session's colour + depth frames and its ground truth,
    ``(frames, reference)``; the session is :func:`simulated`'s (rendered once per run)."""
    from iloco.recording import SessionReader
    from iloco.types import RgbdFrame

    def load(scenario: str = "room-loop", **kwargs):
        reader = SessionReader(simulated(scenario, **kwargs))
        frames = [e for e in reader.events() if isinstance(e, RgbdFrame)]
        return frames, reader.reference()

    return load
