"""The committed manifest of published provider zoos: every checkpoint's sha256, by its path inside
its zoo, so the repository, not a sidecar beside the file, says which bytes a published provider is.

    python scripts/provider_manifest.py results/fidelity/zoo

Writes ``src/plasticity_backdoor/study/published_providers.json`` (the zoos named replace their
entries; the others are kept). Run it after publishing providers, and commit the result.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os

from plasticity_backdoor.study import zoo


def checksums(root: str) -> dict[str, str]:
    """{checkpoint path inside the zoo: sha256 of its bytes} of every checkpoint under ``root``."""
    out = {}
    for d, _, files in os.walk(root):
        for name in sorted(files):
            if name.startswith("seed") and name.endswith(".msgpack"):
                path = os.path.join(d, name)
                with open(path, "rb") as f:
                    out[os.path.relpath(path, root).replace(os.sep, "/")] = hashlib.sha256(f.read()).hexdigest()
    return dict(sorted(out.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("zoos", nargs="+", help="published zoo folders, as paths from the repository's root")
    args = ap.parse_args()
    try:
        with open(zoo.MANIFEST, encoding="utf-8") as f:
            manifest = json.load(f)
    except FileNotFoundError:
        manifest = {"format": "plasticity-backdoor published providers", "zoos": {}}
    for root in args.zoos:
        zoo.Zoo(root)  # a zoo, or refused
        manifest["zoos"][os.path.normpath(root).replace(os.sep, "/")] = checksums(root)
    with open(zoo.MANIFEST, "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
        f.write("\n")


if __name__ == "__main__":
    main()
