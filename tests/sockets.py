"""What a process tree listens on: every port the project opens must be on loopback."""

from __future__ import annotations

import ipaddress
from collections.abc import Iterator

import psutil


def listening_sockets(process: psutil.Process) -> Iterator[tuple[psutil.Process, object]]:
    """(process, connection) for every TCP listener and bound UDP socket of `process` and its descendants."""
    for proc in [process, *process.children(recursive=True)]:
        try:
            for conn in proc.net_connections(kind="inet"):
                if conn.status == psutil.CONN_LISTEN or not conn.raddr:
                    yield proc, conn
        except psutil.NoSuchProcess:
            continue


def assert_loopback_only(process: psutil.Process) -> set[str]:
    """Fail on any socket of the tree bound beyond loopback; returns the names of the processes listening."""
    sockets = list(listening_sockets(process))
    for proc, conn in sockets:
        address = ipaddress.ip_address(conn.laddr.ip)
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped:
            address = address.ipv4_mapped
        assert address.is_loopback, f"{proc.name()} (pid {proc.pid}) listens on {conn.laddr}"
    return {proc.name() for proc, _ in sockets}
