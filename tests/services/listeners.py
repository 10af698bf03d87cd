"""Which TCP sockets a process tree listens on, read from /proc (Linux): /proc/net/tcp{,6} gives
each listening socket's address and inode, /proc/<pid>/fd maps inodes to processes."""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import socket
import struct


@dataclasses.dataclass(frozen=True)
class Listener:
    address: str
    port: int
    pid: int
    process: str  # the command's first words, e.g. "gcs_server", "raylet", "ray::DashboardAgent"

    @property
    def loopback(self) -> bool:
        ip = ipaddress.ip_address(self.address)
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        return ip.is_loopback


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(entry))
    return kids


def process_tree(root: int) -> list[int]:
    kids, out, todo = _children(), [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += kids.get(pid, [])
    return out


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return inodes
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


def _address(hex_address: str, v6: bool) -> tuple[str, int]:
    ip, port = hex_address.split(":")
    raw = bytes.fromhex(ip)
    if v6:  # four host-order 32-bit words
        raw = b"".join(struct.pack("<I", struct.unpack(">I", raw[i:i + 4])[0]) for i in range(0, 16, 4))
        return socket.inet_ntop(socket.AF_INET6, raw), int(port, 16)
    return socket.inet_ntoa(struct.pack("<I", int(ip, 16))), int(port, 16)


def _process_name(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline") as f:
            argv = [a for a in f.read().split("\0") if a]
    except OSError:
        return "?"
    if not argv:
        return "?"
    name = os.path.basename(argv[0])
    if name.startswith("python") and len(argv) > 1:  # python -u monitor.py, python .../corridor serve
        rest = [a for a in argv[1:] if not a.startswith("-")]
        return os.path.basename(rest[0]) if rest else name
    return name.split()[0] if name.startswith("ray::") else name


def listeners(root: int) -> list[Listener]:
    """Every listening TCP socket of ``root`` and its descendants."""
    owner = {}
    for pid in process_tree(root):
        for inode in _socket_inodes(pid):
            owner[inode] = pid
    found = []
    for table, v6 in (("tcp", False), ("tcp6", True)):
        with open(f"/proc/net/{table}") as f:
            rows = f.read().splitlines()[1:]
        for row in rows:
            fields = row.split()
            if fields[3] != "0A":  # TCP_LISTEN
                continue
            inode = int(fields[9])
            if inode in owner:
                address, port = _address(fields[1], v6)
                found.append(Listener(address, port, owner[inode], _process_name(owner[inode])))
    return sorted(found, key=lambda x: (x.process, x.port))
