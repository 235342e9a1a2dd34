"""What a process tree listens on: every port the project opens must be on loopback."""

from __future__ import annotations

import ipaddress
from collections.abc import Iterator
from typing import NamedTuple

import psutil


class Listener(NamedTuple):
    """One socket of the tree, with its process's name read while the process was alive."""

    name: str
    pid: int
    connection: object


def listening_sockets(process: psutil.Process) -> Iterator[Listener]:
    """Every TCP listener and bound UDP socket of `process` and its descendants.

    A process that exits while it is looked at is left out (its sockets are gone with it).
    """
    for proc in [process, *process.children(recursive=True)]:
        try:
            name = proc.name()
            connections = proc.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.ZombieProcess):
            continue
        for conn in connections:
            if conn.status == psutil.CONN_LISTEN or not conn.raddr:
                yield Listener(name, proc.pid, conn)


def assert_loopback_only(process: psutil.Process) -> set[str]:
    """Fail on any socket of the tree bound beyond loopback; returns the names of the processes listening."""
    sockets = list(listening_sockets(process))
    for listener in sockets:
        address = ipaddress.ip_address(listener.connection.laddr.ip)
        if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped:
            address = address.ipv4_mapped
        assert address.is_loopback, (
            f"{listener.name} (pid {listener.pid}) listens on {listener.connection.laddr}"
        )
    return {listener.name for listener in sockets}
