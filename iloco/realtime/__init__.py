"""The live path: SLAM on the phone's streams as they arrive (``iloco serve``, ``iloco demo``).

``runner`` runs the stream server with a SLAM on every session (the loop of ``iloco run``,
with back-pressure upstream) and writes each session's outputs beside its recording;
``status`` is what it shows while it runs; ``api`` is :func:`live`, the same for robot code
in the same process (``for estimate in iloco.live(): ...``).
"""

from iloco.realtime.api import live

__all__ = ["live"]
