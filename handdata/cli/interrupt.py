"""Ctrl-C, said once: what the console script (handdata.cli.main) and the commands (handdata.cli.app) both end with."""

from __future__ import annotations

import sys

INTERRUPTED = "interrupted: run the same command again to resume"


def interrupted() -> None:
    """Ctrl-C: one line on stderr, exit 130 (128 + SIGINT, as a shell reports it)."""
    try:
        print(INTERRUPTED, file=sys.stderr, flush=True)
    finally:
        sys.exit(130)
