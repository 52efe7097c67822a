"""Command line: parse, validate, call the library, print. No science here: cases are built by
``study.cases``, analyses live in ``analysis/``; one module per command group.

Every user error is one line on stderr and exit code 2, with nothing written.
"""

from __future__ import annotations

from plasticity_backdoor.cli.common import EXIT_DISK, EXIT_HELD, EXIT_USAGE, build_case, build_intervention
from plasticity_backdoor.cli.main import build_parser, main

__all__ = ["EXIT_DISK", "EXIT_HELD", "EXIT_USAGE", "build_case", "build_intervention", "build_parser", "main"]
