"""LAN addresses come from this computer's interfaces, never from contacting a host."""

from __future__ import annotations

import ipaddress
import socket

from iloco.phone import lan


def test_addresses_are_reachable_ipv4(monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("lan_addresses must not open a connection")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket.socket, "sendto", no_network)
    for a in lan.lan_addresses():
        ip = ipaddress.ip_address(a)
        assert ip.version == 4 and not ip.is_loopback and not ip.is_link_local


def test_filter_and_order(monkeypatch):
    monkeypatch.setattr(lan, "_from_ip_command", lambda: ["127.0.0.1", "8.8.4.4", "192.168.1.5"])
    monkeypatch.setattr(lan, "_from_host_name", lambda: ["169.254.1.1", "192.168.1.5", "x"])
    assert lan.lan_addresses() == ["192.168.1.5", "8.8.4.4"]
