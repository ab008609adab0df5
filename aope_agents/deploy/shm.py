"""The Fast DDS shared-memory files of a deployment's nodes, and their removal once a node was killed (no ROS
import; Linux /proc).

Fast DDS, the RMW of Jazzy, names no file after a process: each participant has a segment
/dev/shm/fastrtps_<16 random hex digits>, guarded by its lock file fastrtps_<hex>_el that the owning process holds
locked (/proc/locks gives the holder's PID), and it listens on port segments fastrtps_port<N> (lock file
fastrtps_port<N>_el, mutex sem.fastrtps_port<N>_mutex) that every participant sending to it maps too, counting its
references. A process that ends normally unlinks its segment and drops its references; a SIGKILLed one cannot:
its segment stays for good, and every port it had mapped keeps a reference that no one drops, so that port
outlives all of its users.

So, while a node runs, the supervisor notes by its PID the files it owns (locks in /proc/locks: its segment and
the ports it listens on) and, less often, the ports it maps (/proc/PID/maps: those of the participants it sends to,
ours and any other) (NodeShm.note); when the node was killed it removes at once the participant segments that
node owned (their names are never used again) and, at the deployment's end, the deployment's ports that no
running process maps any more (a respawned node may listen on its port again meanwhile). A file is
compared by device and inode, so that one made anew under the same name is never taken for the dead node's.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

__all__ = ["SHM_DIR", "NodeShm", "mapped_ports", "owned_shm_files", "own_segments", "remove_unused_ports",
           "unused"]

SHM_DIR = "/dev/shm/"
_SEGMENT_LOCK = re.compile(r"/dev/shm/fastrtps_[0-9a-f]+_el")
_PORT = re.compile(r"/dev/shm/fastrtps_port\d+")
_PORT_LOCK = re.compile(r"/dev/shm/fastrtps_port\d+_el")
_Identity = tuple[int, int]
"""(device, inode) of a file"""


def _identity(path: str) -> _Identity | None:
    try:
        status = os.stat(path)
    except OSError:
        return None
    return status.st_dev, status.st_ino


def _locks_by_pid() -> dict[int, set[int]]:
    """Per PID, the inodes of the files it holds locked (/proc/locks, blocked waiters left out)."""
    try:
        lines = [line.split() for line in Path("/proc/locks").read_text().splitlines() if "->" not in line]
    except OSError:
        return {}
    locks: dict[int, set[int]] = {}
    for fields in lines:
        locks.setdefault(int(fields[4]), set()).add(int(fields[5].split(":")[2]))
    return locks


def _locked_inodes() -> set[int]:
    """The inodes of the files anyone holds locked."""
    return set().union(*_locks_by_pid().values())


def _shm_files() -> dict[int, tuple[str, _Identity]]:
    """The files in /dev/shm by inode: their path and identity (one directory read, no stat a file)."""
    try:
        device = os.stat(SHM_DIR).st_dev
        with os.scandir(SHM_DIR) as entries:
            return {entry.inode(): (SHM_DIR + entry.name, (device, entry.inode())) for entry in entries}
    except OSError:
        return {}


def _owned(inodes: set[int], files: dict[int, tuple[str, _Identity]]) -> dict[str, _Identity]:
    return dict(files[inode] for inode in inodes if inode in files)


def owned_shm_files(pid: int) -> set[str]:
    """The /dev/shm files a process holds a lock on: Fast DDS locks its own segments' '_el' files (and its ports'),
    while it only maps the segments of the participants it talks to."""
    inodes = _locks_by_pid().get(pid, set())
    return set(_owned(inodes, _shm_files())) if inodes else set()


def own_segments(pid: int) -> set[str]:
    """A process's own participant segments: the lock files it holds and the segments they guard."""
    locks = {path for path in owned_shm_files(pid) if _SEGMENT_LOCK.fullmatch(path)}
    return locks | {path[: -len("_el")] for path in locks}


def _port_files(port: str) -> tuple[str, str, str]:
    """A port segment, its lock file and its mutex."""
    return port, f"{port}_el", f"{SHM_DIR}sem.{Path(port).name}_mutex"


def mapped_ports(pid: int) -> set[str]:
    """The Fast DDS port segments a process maps: its own and those of every participant it sends to."""
    try:
        lines = Path(f"/proc/{pid}/maps").read_text().splitlines()
    except OSError:
        return set()
    return {line.split()[-1] for line in lines if _PORT.fullmatch(line.split()[-1])}


def _mapped_identities() -> set[_Identity]:
    """The /dev/shm files some live process maps, by device and inode (a process in another mount namespace maps
    another file of the same name)."""
    in_use: set[_Identity] = set()
    for maps in Path("/proc").glob("[0-9]*/maps"):
        try:
            lines = maps.read_text().splitlines()
        except OSError:
            continue
        for fields in (line.split() for line in lines if SHM_DIR in line):
            major, minor = fields[3].split(":")
            in_use.add((os.makedev(int(major, 16), int(minor, 16)), int(fields[4])))
    return in_use


def unused(files: set[str]) -> set[str]:
    """Those of the existing `files` that no live process maps."""
    identities = {identity: path for path in files if (identity := _identity(path)) is not None}
    in_use = _mapped_identities() if identities else set()
    return {path for identity, path in identities.items() if identity not in in_use}


def remove_unused_ports(ports: set[str]) -> set[str]:
    """Remove the port segments (with their lock files and mutexes) that no one maps any more; the files removed."""
    removed = set()
    for port in unused(ports):
        for path in _port_files(port):
            if os.path.exists(path):
                Path(path).unlink(missing_ok=True)
                removed.add(path)
    return removed


class NodeShm:
    """The shared-memory files of the nodes of one deployment, noted while they run, removed once they are killed."""

    def __init__(self) -> None:
        self._owned: dict[int, dict[str, _Identity]] = {}
        """per PID: the files it held locked when last noted, with their identity"""
        self._ports: set[str] = set()
        """the ports any node of the deployment listened on or mapped"""
        self._killed = False

    def note(self, pids: list[int], read_maps: bool) -> None:
        """Note the files these running processes own and the ports they listen on (from one read of /proc/locks
        and of /dev/shm: cheap enough for every turn of the supervisor's loop), and if `read_maps` the ports they
        map (each /proc/PID/maps costs a few ms of kernel time, under the node's memory-map lock) (adds to what
        was noted)."""
        locks, files = _locks_by_pid(), _shm_files()
        for pid in pids:
            owned = _owned(locks.get(pid, set()), files)
            self._owned.setdefault(pid, {}).update(owned)
            self._ports |= {path.removesuffix("_el") for path in owned if _PORT_LOCK.fullmatch(path)}
            if read_maps:
                self._ports |= mapped_ports(pid)

    def remove_owned(self, pid: int) -> set[str]:
        """Process `pid` was killed: remove its participant segments (each with its lock file) that are still the
        files it held and that no one holds locked now; the files removed. Its ports, owned or mapped, are left to
        the end (remove_unused_ports): a respawned node may listen on the same port again, and the others still
        map it."""
        owned = self._owned.pop(pid, {})
        self._killed = True
        locked = _locked_inodes()
        removed = set()
        for lock, identity in owned.items():
            if not _SEGMENT_LOCK.fullmatch(lock) or _identity(lock) != identity or identity[1] in locked:
                continue
            for path in (lock.removesuffix("_el"), lock):
                if os.path.exists(path):
                    Path(path).unlink(missing_ok=True)
                    removed.add(path)
        return removed

    def forget(self, pid: int) -> None:
        """Process `pid` ended normally: it removed its files itself."""
        self._owned.pop(pid, None)

    def remove_unused_ports(self) -> set[str]:
        """At the deployment's end, if a node was killed: remove the deployment's ports that no live process maps
        now (those the killed node had mapped, a reference no one drops; the nodes that ended normally dropped
        theirs). The union of every node's ports: a node killed right after it first sent to a port was noted
        without it, but that port's listener was noted with it."""
        removed = remove_unused_ports(self._ports) if self._killed else set()
        self._ports, self._killed = set(), False
        return removed
