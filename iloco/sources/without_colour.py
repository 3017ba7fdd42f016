"""Any source with its colour dropped (``-o colour=false``): the depth-only path of every part
(depth ICP, loops from depth alone) tested on any simulated or recorded session."""

from __future__ import annotations

from collections.abc import Iterator

from iloco.sources.base import Source, yes_no
from iloco.types import Event, RgbdFrame, Trajectory


def colour_option(value: object) -> bool:
    """The ``colour`` option as a yes/no."""
    return yes_no(value, "colour")


class WithoutColour:
    """``source``'s events with every frame's colour left out (frames with nothing else are
    dropped); the rest of the source as it is."""

    def __init__(self, source: Source) -> None:
        self._source = source
        self.name = f"{source.name} (colour dropped)"

    def __getattr__(self, name: str):
        return getattr(self._source, name)

    @property
    def metadata(self) -> dict:
        meta = dict(self._source.metadata)
        meta["colour_dropped"] = True
        streams = meta.get("image_streams")
        if isinstance(streams, list):
            meta["image_streams"] = [s for s in streams if "colour" not in str(s).lower()]
        return meta

    def events(self) -> Iterator[Event]:
        for event in self._source.events():
            if isinstance(event, RgbdFrame) and event.colour is not None:
                if event.depth is None:
                    continue
                event = RgbdFrame(
                    event.t, event.depth_intrinsics, None, event.depth, event.confidence
                )
            yield event

    def reference(self) -> Trajectory | None:
        return self._source.reference()
