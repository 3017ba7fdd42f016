"""``iloco doctor``: everything a user's install needs, checked at once, with the fix for each gap.

The checks are plain functions of what they probe (package metadata, a shared-library loader,
the cache folders, sockets), so that a test can pretend a part is missing without breaking the
machine. Nothing is imported that a missing part would make fail: extras are looked up by their
distribution's metadata and their shared libraries loaded with :mod:`ctypes`.
"""

from __future__ import annotations

import ctypes
import importlib.metadata as metadata
import os
import platform
import socket
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from packaging.requirements import Requirement
from packaging.version import InvalidVersion, Version

from iloco.optional import EXTRAS, apt_line

OK, WARN, MISSING, INFO = "ok", "warn", "missing", "info"
#: The phone app's ports (video + depth, IMU): what ``iloco serve`` listens on by default.
PHONE_PORTS = (25005, 13005)


@dataclass
class Check:
    """One row of the doctor's table."""

    section: str
    name: str
    status: str
    detail: str
    fix: str = ""
    #: A failure here stops iloco's main job (a required dependency), not just an extra.
    required: bool = False


def load_shared_library(soname: str) -> bool:
    """Whether the dynamic loader finds ``soname`` (the probe the doctor uses by default)."""
    try:
        ctypes.CDLL(soname)
    except OSError:
        return False
    return True


def _installed_version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _requirements() -> list[Requirement]:
    try:
        return [Requirement(r) for r in metadata.requires("iloco") or []]
    except metadata.PackageNotFoundError:
        return []


def _inside(requirement: Requirement, version: str) -> bool:
    try:
        return requirement.specifier.contains(Version(version), prereleases=True)
    except InvalidVersion:
        return False


def _applies_here(requirement: Requirement) -> bool:
    """Whether the requirement's marker holds on this platform, with or without an extra."""
    if requirement.marker is None:
        return True
    return any(requirement.marker.evaluate({"extra": e}) for e in ["", *EXTRAS, "test"])


def _extra_of(requirement: Requirement) -> str | None:
    """The extra a requirement belongs to (None: a required dependency)."""
    if requirement.marker is None:
        return None
    for name in [*EXTRAS, "test"]:
        if requirement.marker.evaluate({"extra": name}) and not requirement.marker.evaluate(
            {"extra": ""}
        ):
            return name
    return None


def dependency_checks(
    requirements: list[Requirement] | None = None,
    version_of: Callable[[str], str | None] = _installed_version,
) -> list[Check]:
    """Each declared dependency: installed, and inside the bounds iloco was tested with."""
    reqs = _requirements() if requirements is None else requirements
    rows = []
    for req in reqs:
        if not _applies_here(req):  # another platform's (open3d where open3d-cpu is built)
            continue
        extra = _extra_of(req)
        if extra == "test":
            continue
        bounds = str(req.specifier) or "any"
        version = version_of(req.name)
        section = "dependency" if extra is None else f"extra {extra}"
        if version is None:
            if extra is None:
                rows.append(
                    Check(
                        section,
                        req.name,
                        MISSING,
                        f"not installed (needs {bounds})",
                        "pip install --force-reinstall iloco",
                        required=True,
                    )
                )
            continue  # a missing extra is reported once, under extras
        if _inside(req, version):
            rows.append(Check(section, req.name, OK, f"{version} (tested: {bounds})"))
        else:
            rows.append(
                Check(
                    section,
                    req.name,
                    WARN if extra else MISSING,
                    f"{version} is outside the tested bounds {bounds}",
                    f"pip install '{req.name}{req.specifier}'",
                    required=extra is None,
                )
            )
    return rows


def extra_checks(
    load_library: Callable[[str], bool] = load_shared_library,
    version_of: Callable[[str], str | None] = _installed_version,
) -> list[Check]:
    """Which extras are installed, and the system libraries each would load."""
    rows = []
    for extra in EXTRAS.values():
        found = [(d, v) for d in extra.distributions if (v := version_of(d)) is not None]
        missing_libs = [(lib, pkg) for lib, pkg in extra.system_libraries if not load_library(lib)]
        if found:
            dist, version = found[0]
            rows.append(Check("extra", extra.name, OK, f"{dist} {version}: {extra.purpose}"))
        else:
            rows.append(
                Check("extra", extra.name, INFO, f"not installed: {extra.purpose}", extra.pip_line)
            )
        for lib, pkg in extra.system_libraries:
            absent = (lib, pkg) in missing_libs
            rows.append(
                Check(
                    "system library",
                    lib,
                    (WARN if found else INFO) if absent else OK,
                    f"{'not found' if absent else 'found'} (the {extra.name} extra loads it)",
                    apt_line([pkg]) if absent else "",
                )
            )
        if missing_libs and len(missing_libs) > 1:
            rows.append(
                Check(
                    "system library",
                    f"all for {extra.name}",
                    WARN if found else INFO,
                    f"{len(missing_libs)} missing",
                    apt_line([p for _, p in missing_libs]),
                )
            )
    return rows


def _numba_cache_dir() -> tuple[Path, str]:
    if os.environ.get("NUMBA_CACHE_DIR"):
        return Path(os.environ["NUMBA_CACHE_DIR"]), "$NUMBA_CACHE_DIR"
    return Path(__file__).parent, "beside iloco's modules (__pycache__)"


def _folder_size(folder: Path, pattern: str = "*") -> tuple[int, int]:
    files = [p for p in folder.rglob(pattern) if p.is_file()] if folder.is_dir() else []
    return len(files), sum(p.stat().st_size for p in files)


def cache_checks() -> list[Check]:
    """The compiled-kernel cache (warm: no minute of compiling) and the simulation cache."""
    from iloco.sources.sim import cache_dir

    rows = []
    folder, where = _numba_cache_dir()
    count, size = _folder_size(folder, "*.nbi")
    rows.append(
        Check(
            "cache",
            "numba",
            OK if count else INFO,
            f"{folder} ({where}): "
            + (
                f"warm, {count} kernels, {size / 1e6:.1f} MB"
                if count
                else "cold: the first run compiles for about a minute"
            ),
        )
    )
    sim = cache_dir()
    count, size = _folder_size(sim, "*.mcap")
    rows.append(
        Check(
            "cache",
            "simulation",
            OK if count else INFO,
            f"{sim}: {count} sessions, {size / 1e6:.1f} MB"
            if count
            else f"{sim}: empty (iloco demo renders its session once)",
        )
    )
    return rows


def port_free(port: int, host: str = "0.0.0.0") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def network_checks(ports: tuple[int, ...] = PHONE_PORTS) -> list[Check]:
    """Where the phone should connect, and whether the app's ports are free to listen on."""
    from iloco.phone.lan import lan_addresses

    addresses = lan_addresses()
    rows = [
        Check(
            "network",
            "LAN addresses",
            OK if addresses else WARN,
            ", ".join(addresses) if addresses else "none: is this computer on the phone's Wi-Fi?",
        )
    ]
    for port in ports:
        free = port_free(port)
        rows.append(
            Check(
                "network",
                f"port {port}",
                OK if free else WARN,
                "free" if free else "in use (is another iloco serve running?)",
                "" if free else f"stop that program, or iloco serve --{_port_flag(port)} N",
            )
        )
    return rows


def _port_flag(port: int) -> str:
    return "video-port" if port == PHONE_PORTS[0] else "imu-port"


def diagnose(load_library: Callable[[str], bool] = load_shared_library) -> dict:
    """Every check, and whether iloco's required parts are all there (``ok``)."""
    from iloco import __version__

    rows = [
        Check(
            "python",
            "python",
            OK if sys.version_info[:2] in ((3, 11), (3, 12)) else WARN,
            f"{platform.python_version()} ({sys.executable}); tested: 3.11, 3.12",
        ),
        Check("python", "iloco", OK, __version__),
        *dependency_checks(),
        *extra_checks(load_library),
        *cache_checks(),
        *network_checks(),
    ]
    ok = not any(r.required and r.status == MISSING for r in rows)
    return {"ok": ok, "checks": [asdict(r) for r in rows]}
