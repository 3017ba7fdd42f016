"""The one interface every input implements, so that everything downstream is tested once.

A source yields ``ImuSample`` and ``RgbdFrame`` events in time order, converted to the
project's conventions (see docs/architecture.md): camera in OpenCV axes, depth in metres with
NaN for none, specific force in m/s^2 (or gravity-removed acceleration, flagged), IMU in the
device frame, timestamps in seconds, reference poses camera-to-world.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from iloco.types import Event, Trajectory


class SourceError(ValueError):
    """An input that cannot be read: says which file and why."""


@runtime_checkable
class Source(Protocol):
    """What a loader, a recording, the simulator and the live server all offer."""

    #: A short description for logs ("Stray Scanner folder ...").
    name: str

    @property
    def metadata(self) -> dict:
        """The session's description: ``source`` (kind), ``device``, ``protocol``, ``timing``
        (``capture`` or ``send``), ``image_streams``, intrinsics and resolutions, clock offsets,
        ``gravity_removed``, ``world_frame`` (e.g. ``"gravity z-up"``, ``"arkit y-up"``),
        and anything the loader had to drop or guess (``warnings``: list of strings)."""
        ...

    def events(self) -> Iterator[Event]:
        """Events in non-decreasing time order."""
        ...

    def reference(self) -> Trajectory | None:
        """The reference camera trajectory (camera-to-world, OpenCV camera axes), if any."""
        ...


#: How a yes/no option may be written on the command line.
YES_NO_WORDS = {"true": True, "yes": True, "1": True, "false": False, "no": False, "0": False}


def yes_no(value: object, what: str) -> bool:
    """A yes/no source option as a bool (the command line gives words); ``what`` names it in
    the error."""
    if isinstance(value, bool):
        return value
    word = str(value).strip().lower()
    if word not in YES_NO_WORDS:
        raise SourceError(f"{what} must be true or false, not {word!r}")
    return YES_NO_WORDS[word]
