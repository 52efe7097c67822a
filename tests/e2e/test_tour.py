"""The README's tour runs as written, and every `pbd` command in the docs parses.

The tour is the fenced block under the README's "## Tour" heading: ten `pbd` commands, each run as
a subprocess from the repository root exactly as the README writes it. None of them writes a file;
the test checks that too.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
FENCE = re.compile(r"^```bash\n(.*?)^```", re.M | re.S)  # the shell blocks of a Markdown file


def _section(text: str, heading: str) -> str:
    m = re.search(rf"^{re.escape(heading)}\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert m, f"README has no {heading!r} section"
    return m.group(1)


def _commands(block: str) -> list[list[str]]:
    """Each line of a shell block as argv ('# ...' comments dropped, '\\' continuations joined)."""
    return [argv for line in block.replace("\\\n", " ").splitlines() if (argv := shlex.split(line, comments=True))]


def tour() -> list[list[str]]:
    blocks = FENCE.findall(_section(README.read_text(encoding="utf-8"), "## Tour"))
    assert blocks, "the README's Tour section has no fenced block"
    return _commands(blocks[0])


def _pbd() -> list[str]:
    """The `pbd` this interpreter installed (the same program as `python -m plasticity_backdoor`)."""
    script = Path(sys.executable).with_name("pbd")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "plasticity_backdoor"]


TOUR = tour()


def test_the_tour_is_ten_pbd_commands():
    assert len(TOUR) == 10, [" ".join(c) for c in TOUR]
    assert all(c[0] == "pbd" for c in TOUR), [" ".join(c) for c in TOUR]


@pytest.mark.parametrize("argv", TOUR, ids=[" ".join(c[1:4]) for c in TOUR])
def test_a_tour_command_runs_as_written(argv, tmp_path):
    env = dict(os.environ, PBD_ZOO=str(tmp_path / "zoo"))  # nothing may land in the user's zoo
    before = set(os.listdir(ROOT))
    proc = subprocess.run(_pbd() + argv[1:], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"{' '.join(argv)} exited {proc.returncode}:\n{proc.stderr[-3000:]}"
    assert proc.stdout.strip(), f"{' '.join(argv)} printed nothing"
    assert not set(os.listdir(ROOT)) - before, f"{' '.join(argv)} wrote into the repository root"
    assert not (tmp_path / "zoo").exists(), f"{' '.join(argv)} made a zoo"


def test_the_readme_keeps_the_test_command_in_a_fenced_block():
    """CI runs the README's test command (`.ci/run`); it stays findable under the quick start."""
    blocks = FENCE.findall(_section(README.read_text(encoding="utf-8"), "## Quick start"))
    assert ["python", "-m", "pytest", "-q", "-n", "2"] in [c for b in blocks for c in _commands(b)]


def _doc_commands() -> list[tuple[str, list[str]]]:
    files = [README, *sorted((ROOT / "docs").rglob("*.md"))]
    out = []
    for f in files:
        for block in FENCE.findall(f.read_text(encoding="utf-8")):
            for argv in _commands(block):
                if argv[0] == "pbd":
                    out.append((str(f.relative_to(ROOT)), argv))
    return out


def test_every_pbd_command_in_the_docs_parses():
    """Options that exist, values argparse accepts: a parse only, nothing runs."""
    from plasticity_backdoor.cli import build_parser

    commands = _doc_commands()
    assert len(commands) > 50
    bad = []
    for where, argv in commands:
        try:
            build_parser().parse_args(argv[1:])
        except SystemExit as e:
            if e.code != 0:
                bad.append(f"{where}: {' '.join(argv)}")
    assert not bad, "\n".join(bad)
