"""``sim:SCENARIO`` as a source: a simulated session, rendered once and cached on disk.

The cache lives in ``$ILOCO_CACHE_DIR`` (else ``$XDG_CACHE_HOME/iloco``, else
``~/.cache/iloco``), keyed by every simulator option and the iloco version, so that a
changed simulator never serves an old file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, fields
from pathlib import Path
from typing import TYPE_CHECKING

from iloco import __version__
from iloco.recording import SessionReader
from iloco.sources.base import SourceError, yes_no

if TYPE_CHECKING:
    from iloco.sim.session import SimOptions


def cache_dir() -> Path:
    if os.environ.get("ILOCO_CACHE_DIR"):
        return Path(os.environ["ILOCO_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "iloco"


#: Options added after sessions were first cached, at the value that draws what was drawn
#: before them: left out of the key at that value, so that those sessions stay valid.
_LATER_OPTIONS = {"gyro_residual": False, "lap_time": -1.0, "kidnaps": ()}


def cache_key(sim: object) -> str:
    """What names a cached session: every simulator option and the iloco version."""
    options = {
        k: v for k, v in asdict(sim).items() if k not in _LATER_OPTIONS or v != _LATER_OPTIONS[k]
    }
    return json.dumps({"version": __version__, **options}, sort_keys=True)


def sim_options(scenario: str, **options) -> SimOptions:
    """The simulator's options for ``scenario``, from the command line's or a config's values
    (numbers as floats, lists for tuples, yes/no words)."""
    from iloco.sim.session import SimOptions

    known = {f.name for f in fields(SimOptions)}
    unknown = set(options) - known
    if unknown:
        raise SourceError(
            f"sim:{scenario}: unknown option(s) {', '.join(sorted(unknown))}; "
            f"known: {', '.join(sorted(known - {'scenario'}))}"
        )
    for key in ("seed", "start_variant", "blur_samples"):
        if key in options:
            options[key] = int(options[key])
    for key, value in options.items():
        if isinstance(value, list):  # from YAML: a config.yaml's source options
            options[key] = tuple(tuple(v) if isinstance(v, list) else v for v in value)
    for key in ("colour_size", "depth_size"):
        if isinstance(options.get(key), str):  # from the command line: 480x270 (or 480,270)
            options[key] = picture_size(options[key], f"sim:{scenario}: {key}")
    for key in ("blackouts", "kidnaps"):
        if isinstance(options.get(key), str):  # from the command line: START:SECONDS,...
            options[key] = time_spans(options[key], f"sim:{scenario}: {key}")
    if isinstance(options.get("gyro_residual"), str):  # from the command line
        what = f"sim:{scenario}: gyro_residual"
        options["gyro_residual"] = yes_no(options["gyro_residual"], what)
    try:
        return SimOptions(scenario=scenario, **options)
    except (TypeError, ValueError) as err:
        raise SourceError(f"sim:{scenario}: {err}") from None


def picture_size(text: str, what: str) -> tuple[int, int]:
    """``"480x270"`` (or ``"480,270"``, ``"[480, 270]"``): a picture's width and height."""
    parts = text.strip().strip("[]()").replace("x", ",").replace("X", ",").split(",")
    try:
        w, h = (int(p.strip()) for p in parts)
        if w <= 0 or h <= 0:
            raise ValueError
    except ValueError:
        raise SourceError(f"{what} takes WIDTHxHEIGHT, e.g. 480x270, not {text!r}") from None
    return w, h


def time_spans(text: str, what: str) -> tuple[tuple[float, float], ...]:
    """``"30:2"`` or ``"30:2,50:1"``: (start, seconds) spans, as ``--blackout`` takes them."""
    spans = []
    for part in text.replace(";", ",").split(","):
        start, sep, seconds = part.strip().partition(":")
        try:
            if not sep:
                raise ValueError
            spans.append((float(start), float(seconds)))
        except ValueError:
            raise SourceError(
                f"{what} takes START:SECONDS[,START:SECONDS...], not {text!r}"
            ) from None
    return tuple(spans)


def resolved_sim_options(scenario: str, **options) -> dict:
    """Every simulator option of this session (defaults included), as a config records them."""
    sim = asdict(sim_options(scenario, **options))
    del sim["scenario"]
    return sim


def open_simulated(scenario: str, **options) -> SessionReader:
    """The session of ``scenario`` with simulator ``options`` (SimOptions fields)."""
    from iloco.sim.session import write_session

    sim = sim_options(scenario, **options)
    key = cache_key(sim)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    folder = cache_dir() / "sim"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{scenario}-{digest}.mcap"
    if not path.exists():
        partial = path.with_suffix(f".{os.getpid()}.partial")
        write_session(sim, partial)
        partial.replace(path)  # atomic: a half-written file is never served
    return SessionReader(path)
