"""Where a study store's file may live and how it is read without writing beside it: network
filesystems are refused (SQLite's WAL shares its index through one host's memory), read-only
folders are read immutable or through a temporary copy."""

from __future__ import annotations

import os
import sqlite3
import urllib.parse

# filesystems a store must not live on: SQLite's WAL keeps its index in shared memory, which one
# host's processes share and another host's do not, and these filesystems' locks are not reliable
NETWORK_FS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "ncpfs", "afs", "9p", "lustre", "gpfs", "ceph",
              "glusterfs", "beegfs", "fuse.sshfs", "fuse.glusterfs", "fuse.cephfs", "fuse.s3fs", "fuse.gcsfuse",
              "fuse.juicefs", "fuse.rclone", "davfs", "fuse.davfs2")


def mounts() -> list[tuple[str, str]]:
    """(mount point, filesystem type) of every mount this process sees (none off Linux)."""
    try:
        with open("/proc/self/mounts", encoding="utf-8") as f:
            rows = [line.split() for line in f]
    except OSError:
        return []
    unescape = lambda p: p.replace("\\040", " ").replace("\\011", "\t").replace("\\134", "\\")
    return [(unescape(r[1]), r[2]) for r in rows if len(r) >= 3]


def filesystem(path: str) -> str | None:
    """The type of the filesystem that holds ``path`` (its deepest mount point), or None."""
    real = os.path.realpath(path)
    best, kind = "", None
    for point, fstype in mounts():
        inside = real == point or real.startswith(point.rstrip("/") + "/")
        if inside and len(point) >= len(best):
            best, kind = point, fstype
    return kind


def uri(path: str, mode: str) -> str:
    """``path`` as an SQLite URI opened in ``mode`` (``ro``: nothing is ever written to it)."""
    return f"file:{urllib.parse.quote(path)}?mode={mode}"


def writable(folder: str) -> bool:
    """Whether files may be made and removed in ``folder``."""
    return os.access(folder, os.W_OK | os.X_OK)


def tidy(path: str) -> None:
    """Remove the empty -wal and the -shm a read-only reader left beside the store at ``path``: a
    connection that may write opens and closes it, and SQLite removes them only if it is the last
    connection (another process reading or writing the store keeps them). The store's bytes are not
    touched: an empty WAL has nothing to copy back."""
    wal = path + "-wal"
    if os.path.isfile(wal) and os.path.getsize(wal) == 0 and os.access(path, os.W_OK):
        db = sqlite3.connect(path, timeout=1)
        try:
            db.execute("PRAGMA query_only=ON")
            db.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        except sqlite3.Error:
            pass  # busy: the other connection's close removes them
        finally:
            db.close()


def source_uri(path: str) -> tuple[str, str | None]:
    """(URI, temporary folder or None) to read the store at ``path`` without writing anything
    beside it. SQLite reads a WAL store through a ``-shm`` file it creates in the store's folder;
    where that folder may not be written (a read-only mount, an archive, ``chattr +i``) the store is
    opened ``immutable=1`` when it has no WAL to replay, else read through a temporary copy of the
    file and its WAL (the caller removes the folder)."""
    if writable(os.path.dirname(path)):
        return uri(path, "ro"), None
    wal = path + "-wal"
    if not (os.path.isfile(wal) and os.path.getsize(wal) > 0):
        return uri(path, "ro") + "&immutable=1", None
    import shutil
    import tempfile

    tmp = tempfile.mkdtemp(prefix="pbd-store-")
    copy = os.path.join(tmp, os.path.basename(path))
    shutil.copyfile(path, copy)
    shutil.copyfile(wal, copy + "-wal")
    return uri(copy, "ro"), tmp
