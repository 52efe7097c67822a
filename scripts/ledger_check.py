"""Whether a ledger's checkpoints are whole where they were committed: every manifest under
``inflight/`` (and ``providers/.inflight/``) names a msgpack that is there with the manifest's
sha256. A campaign writes each file atomically, but a commit taken while it runs reads the folder
file by file, so it can catch a manifest beside the msgpack its successor replaced; such a
checkpoint would be set aside on resume (its batch starting afresh). Check before pushing, and
commit again where it fails.

    python scripts/ledger_check.py results/headline/ledger            # the working tree
    python scripts/ledger_check.py results/headline/ledger --git HEAD # what a commit holds (or ':' for the index)

Prints one line per checkpoint; exit 1 where one is not whole, 2 on bad input.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import posixpath
import subprocess
import sys
from collections.abc import Callable

FOLDERS = ("inflight", "providers/.inflight")


class BadInput(Exception):
    """What the command line named cannot be read (exit 2)."""


def _reader(ledger: str, rev: str | None) -> tuple[Callable[[str], bytes | None], Callable[[str], list[str]]]:
    """(read a file of the ledger, list a folder's names) in the working tree or at ``rev``."""
    if rev is None:
        def read(rel: str) -> bytes | None:
            path = os.path.join(ledger, rel)
            if not os.path.isfile(path):
                return None
            with open(path, "rb") as f:
                return f.read()

        def names(rel: str) -> list[str]:
            path = os.path.join(ledger, rel)
            return sorted(os.listdir(path)) if os.path.isdir(path) else []
        return read, names
    top = subprocess.run(["git", "-C", ledger, "rev-parse", "--show-prefix"], capture_output=True, text=True)
    if top.returncode != 0:
        raise BadInput(f"{ledger} is not inside a git work tree")
    prefix = top.stdout.strip()
    if rev != ":" and subprocess.run(["git", "-C", ledger, "rev-parse", "--verify", "-q", f"{rev}^{{commit}}"],
                                     capture_output=True).returncode != 0:
        raise BadInput(f"--git {rev}: not a commit of this repository (give a commit, or ':' for the index)")

    def read(rel: str) -> bytes | None:
        out = subprocess.run(["git", "-C", ledger, "show", f"{rev}:{prefix}{rel}" if rev != ":" else f":{prefix}{rel}"],
                             capture_output=True)
        return out.stdout if out.returncode == 0 else None

    def names(rel: str) -> list[str]:
        args = ["ls-files"] if rev == ":" else ["ls-tree", "--name-only", rev]
        out = subprocess.run(["git", "-C", ledger, *args, f"{rel}/"], capture_output=True, text=True)  # cwd-relative
        if out.returncode != 0:
            raise BadInput(f"git {' '.join(args)} failed: {out.stderr.strip()}")
        return sorted(posixpath.basename(p) for p in out.stdout.split())
    return read, names


def check(ledger: str, rev: str | None = None) -> list[tuple[str, bool, str]]:
    """(manifest, whole, why) for every checkpoint manifest of the ledger."""
    read, names = _reader(ledger, rev)
    out = []
    for folder in FOLDERS:
        for name in names(folder):
            if not name.endswith(".json"):
                continue
            rel = posixpath.join(folder, name)
            try:
                meta = json.loads(read(rel) or b"")
                data, sha = meta["data"], meta["sha256"]
            except (ValueError, KeyError, TypeError):
                out.append((rel, False, "not a checkpoint manifest"))
                continue
            blob = read(posixpath.join(folder, data))
            if blob is None:
                out.append((rel, False, f"names {data}, which is not there"))
            elif hashlib.sha256(blob).hexdigest() != sha:
                out.append((rel, False, f"{data} does not match the manifest's sha256"))
            else:
                out.append((rel, True, f"update {meta.get('done')}/{meta.get('total')}, written {meta.get('written')}"))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ledger")
    ap.add_argument("--git", default=None, metavar="REV", help="check what commit REV holds (':' the index)")
    a = ap.parse_args(argv)
    if not os.path.isfile(os.path.join(a.ledger, "LEDGER.json")):
        print(f"ledger_check: {a.ledger} is not a ledger (no LEDGER.json)", file=sys.stderr)
        return 2
    try:
        rows = check(a.ledger, a.git)
    except BadInput as e:
        print(f"ledger_check: {e}", file=sys.stderr)
        return 2
    for rel, ok, why in rows:
        print(f"{'ok' if ok else 'NOT WHOLE'}  {rel}: {why}")
    if not rows:
        print("no checkpoint in flight")
    return 0 if all(ok for _, ok, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
