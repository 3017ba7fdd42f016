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
