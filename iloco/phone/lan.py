"""This computer's LAN addresses, to type into the app, found without contacting any host.

The interfaces are read (``ip -j addr``, then the host name's addresses); nothing is sent.
Loopback and link-local addresses are left out: the phone cannot reach them.
"""

from __future__ import annotations

import ipaddress
import json
import shutil
import socket
import subprocess


def _usable(address: str) -> bool:
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return False
    return ip.version == 4 and not (ip.is_loopback or ip.is_link_local or ip.is_unspecified)


def _from_ip_command() -> list[str]:
    exe = shutil.which("ip")
    if exe is None:
        return []
    try:
        out = subprocess.run(
            [exe, "-j", "-4", "addr", "show", "up"],
            capture_output=True,
            text=True,
            timeout=2,
            check=True,
        ).stdout
        interfaces = json.loads(out)
    except (OSError, subprocess.SubprocessError, ValueError):
        return []
    found = []
    for iface in interfaces:
        for info in iface.get("addr_info", []):
            if info.get("family") == "inet" and info.get("scope", "global") == "global":
                found.append(str(info.get("local", "")))
    return found


def _from_host_name() -> list[str]:
    try:
        infos = socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)
    except OSError:
        return []
    return [str(info[4][0]) for info in infos]


def lan_addresses() -> list[str]:
    """IPv4 addresses of this computer that a phone on the same network can reach.

    Private addresses (192.168.x.x, 10.x.x.x, ...) come first: those are the Wi-Fi ones.
    """
    seen: dict[str, None] = {}
    for address in _from_ip_command() + _from_host_name():
        if _usable(address):
            seen.setdefault(address)
    return sorted(seen, key=lambda a: (not ipaddress.ip_address(a).is_private, a))
