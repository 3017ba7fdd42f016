"""The dense map needs the ``dense`` extra (Open3D) and its system libraries: without them
its tests skip, naming the command that mends it."""

import pytest

from iloco.optional import MissingPart, require


@pytest.fixture(autouse=True)
def _open3d():
    try:
        require("dense", "the dense map's tests")
    except MissingPart as err:
        pytest.skip(str(err))
