"""Opening any input by its path: the folder's files say which loader reads it.

``open_source("path")`` detects the kind; ``open_source("kind:path")`` forces it (kinds:
see :data:`KINDS`); ``open_source("sim:room-loop", duration=10)`` simulates (and caches) a
session. Options (e.g. ``imu="fused"`` for ios_logger, intrinsics for plain RGB-D
folders) go to the loader's constructor; ``colour=false``, taken by every source, drops the
colour (:mod:`iloco.sources.without_colour`).
"""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

from iloco.sources.base import Source, SourceError
from iloco.sources.without_colour import WithoutColour, colour_option

#: kind -> (module, class, what its folder holds), in the order detection tries them.
KINDS: dict[str, tuple[str, str, str]] = {
    "stray": ("iloco.sources.stray", "StraySource", "odometry.csv + depth/ (Stray Scanner)"),
    "scanner3d": (
        "iloco.sources.scanner3d",
        "Scanner3dSource",
        "frame_*.json + depth_*.png (3D Scanner App)",
    ),
    "ios_logger": (
        "iloco.sources.ios_logger",
        "IosLoggerSource",
        "two of ARposes.txt, Accel.txt, Gyro.txt, MotARH.txt, Frames.txt (ios_logger)",
    ),
    "tum_rgbd": ("iloco.sources.tum_rgbd", "TumRgbdSource", "rgb.txt + depth.txt (TUM RGB-D)"),
    "euroc": ("iloco.sources.euroc", "EurocSource", "mav0/cam0, mav0/cam1 (EuRoC ASL)"),
    "iloco_npy": (
        "iloco.sources.iloco_npy",
        "IlocoNpySource",
        "video_data_*.npy (iLoco server recording)",
    ),
    "rgbd_folder": (
        "iloco.sources.rgbd_folder",
        "RgbdFolderSource",
        "color/ + depth/ numbered images (plain RGB-D)",
    ),
}


def _loader(kind: str):
    module, cls, _ = KINDS[kind]
    return getattr(importlib.import_module(module), cls)


def detect_kind(path: str | Path) -> str:
    """The kind of input at ``path``: "mcap" or one of :data:`KINDS`."""
    path = Path(path)
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_file():
        if path.suffix == ".mcap":
            return "mcap"
        if path.suffix == ".npy" and _loader("iloco_npy").looks_like(path):
            return "iloco_npy"
        raise SourceError(
            f"{path}: unknown file kind (looked for a .mcap session or a video_data_*.npy "
            "iLoco server recording)"
        )
    for kind in KINDS:
        if _loader(kind).looks_like(path):
            return kind
    looked_for = "; ".join(desc for _, _, desc in KINDS.values())
    raise SourceError(f"{path}: not a folder iloco can read (looked for: {looked_for})")


def resolved_options(path_or_spec: str | Path, **options) -> dict:
    """The options a source was opened with, as a run's config.yaml records them: every
    simulator option of a ``sim:`` source (defaults included), else those given."""
    kind, _, rest = str(path_or_spec).partition(":")
    colour = colour_option(options.pop("colour", True))
    if kind == "sim":
        from iloco.sources.sim import resolved_sim_options

        resolved = resolved_sim_options(rest or "room-loop", **options)
    else:
        resolved = dict(options)
    if not colour:
        resolved["colour"] = False
    return resolved


def open_source(path_or_spec: str | Path, **options) -> Source:
    """The source at ``path_or_spec`` ("PATH" or "KIND:PATH"), opened with ``options``.

    It records how (``source.opened_as``: the spec and :func:`resolved_options`), so that a
    run of it, however it was started (``iloco compare``, code), writes a ``config.yaml``
    that opens it again the same way.
    """
    colour = options.pop("colour", True)
    source = _open(path_or_spec, **options)
    if not colour_option(colour):
        source = WithoutColour(source)
        options["colour"] = False
    try:
        source.opened_as = (str(path_or_spec), resolved_options(path_or_spec, **options))
    except AttributeError:  # a source that takes no attributes: runs name it only
        pass
    return source


def _open(path_or_spec: str | Path, **options) -> Source:
    text = str(path_or_spec)
    kind, _, rest = text.partition(":")
    if kind == "sim":
        from iloco.sources.sim import open_simulated

        return open_simulated(rest or "room-loop", **options)
    if rest and kind in (*KINDS, "mcap"):
        path = Path(rest)
        if not path.exists():
            raise SourceError(f"{path}: no such file or folder")
    else:
        path = Path(text)
        kind = detect_kind(path)
    if kind == "mcap":
        from iloco.recording import RecordingError, SessionReader

        if options:
            raise SourceError(f"{path}: a session file takes no options ({', '.join(options)})")
        try:
            return SessionReader(path)
        except RecordingError as err:
            raise SourceError(str(err)) from None
    cls = _loader(kind)
    try:
        inspect.signature(cls).bind(path, **options)
    except TypeError as err:
        raise SourceError(f"{path}: bad option for a {kind} source ({err})") from None
    return cls(path, **options)
