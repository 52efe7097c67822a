"""Who holds a study's runs: a claim names its process (host, machine, pid), and lapses when that
process dies here or stops renewing it anywhere. Split from the store so the rule reads alone."""

from __future__ import annotations

import functools
import os
import socket
from pathlib import Path

CLAIM_STALE_S = 600.0  # a claim whose process has not renewed it for this long has lapsed
HEARTBEAT_S = 60.0  # how often a study renews its claims


@functools.lru_cache(maxsize=1)
def machine_id() -> str:
    """This kernel's boot and this process's pid namespace ("" where they cannot be read): two
    processes can see each other's pids only when both agree. Two containers may share a hostname
    and even a kernel, never a pid namespace."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip().replace("-", "")[:16]
        ns = os.readlink("/proc/self/ns/pid").rpartition("[")[2].rstrip("]")
    except OSError:
        return ""
    return f"{boot}.{ns}" if boot and ns else ""


def process_owner(pid: int | None = None) -> str:
    """This process (or process ``pid`` beside it) as a claim's owner: host, machine
    (``machine_id``) and pid."""
    return f"{socket.gethostname()}:{machine_id() or '-'}:{os.getpid() if pid is None else pid}"


def owner_alive(owner: str, claimed: float, now: float) -> bool:
    """A claim holds while its process renews it (``Store.heartbeat``) and, where this process can
    see that pid (the same host, boot and pid namespace), while the pid lives: a process killed
    here frees its runs at once; one on another machine, in another container or named the old way
    (host:pid, no machine) frees them when its heartbeat stops, within ``CLAIM_STALE_S``."""
    if now - claimed >= CLAIM_STALE_S:
        return False
    rest, _, pid = owner.rpartition(":")
    host, sep, machine = rest.rpartition(":")
    if not sep or host != socket.gethostname() or not machine_id() or machine != machine_id():
        return True  # its pids are not ours to see: the heartbeat decides
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError):
        return True
    return True
