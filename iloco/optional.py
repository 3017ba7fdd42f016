"""The optional parts (extras) and the system libraries they load, with the command that mends each.

One table, read by the parts themselves (so that a missing one fails with its fix, never with a
traceback) and by ``iloco doctor`` (so that a user sees every gap at once).
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass


@dataclass(frozen=True)
class Extra:
    """An optional part: the pip extra that installs it and what it is for."""

    name: str
    module: str
    distributions: tuple[str, ...]
    purpose: str
    #: Shared libraries the module loads from the operating system (soname -> Debian package).
    system_libraries: tuple[tuple[str, str], ...] = ()

    @property
    def pip_line(self) -> str:
        return f"pip install 'iloco[{self.name}]'"


EXTRAS: dict[str, Extra] = {
    "viewer": Extra("viewer", "rerun", ("rerun-sdk",), "--viewer (the rerun live viewer)"),
    "publish": Extra("publish", "foxglove", ("foxglove-sdk",), "--publish foxglove"),
    "dense": Extra(
        "dense",
        "open3d",
        ("open3d-cpu", "open3d"),
        "the dense map (TSDF fusion)",
        system_libraries=(
            ("libGL.so.1", "libgl1"),
            ("libEGL.so.1", "libegl1"),
            ("libX11.so.6", "libx11-6"),
            ("libusb-1.0.so.0", "libusb-1.0-0"),
            ("libgomp.so.1", "libgomp1"),
        ),
    ),
}

#: Every Debian package named above, by soname, to mend a failed load whichever extra hit it.
DEBIAN_PACKAGES = {lib: pkg for e in EXTRAS.values() for lib, pkg in e.system_libraries}


def apt_line(packages: list[str] | tuple[str, ...]) -> str:
    """The one command that installs these Debian/Ubuntu packages."""
    return "sudo apt-get install -y " + " ".join(dict.fromkeys(packages))


class MissingPart(ImportError):
    """An optional part that cannot be loaded; the message names the command that mends it."""


_SONAME = re.compile(r"(lib[\w.+-]+\.so(?:\.\d+)*)")


def explain(extra: Extra, err: BaseException, feature: str | None = None) -> str:
    """Why ``extra`` did not load, and the command that fixes it."""
    what = feature or extra.purpose
    text = str(err)
    if "cannot open shared object file" in text or isinstance(err, OSError):
        found = _SONAME.search(text)
        lib = found.group(1) if found else None
        if lib is not None and lib in DEBIAN_PACKAGES:
            return (
                f"{what} needs the system library {lib}, which is not installed: "
                f"{apt_line([DEBIAN_PACKAGES[lib]])} (or run `iloco doctor`)"
            )
        return f"{what} could not load a system library ({text}); run `iloco doctor`"
    return f"{what} needs {extra.distributions[0]}: {extra.pip_line}"


def require(name: str, feature: str | None = None):
    """Import the module of extra ``name``, or raise :class:`MissingPart` with the fix."""
    extra = EXTRAS[name]
    try:
        return importlib.import_module(extra.module)
    except (ImportError, OSError) as err:
        raise MissingPart(explain(extra, err, feature)) from err
