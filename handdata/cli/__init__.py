"""The `handdata` command (DESIGN.md §3). `main` is the console script: it imports the commands (handdata.cli.app)
itself, so that a Ctrl-C while they load ends as one line too."""

from __future__ import annotations

import sys

from handdata.cli.interrupt import INTERRUPTED, interrupted  # noqa: F401 (public here too)


def main() -> None:
    try:
        try:
            from handdata.cli.app import run
        except ImportError as exc:  # a base dependency missing or broken: the environment's problem (exit 2)
            print(f"error: handdata cannot start: {exc}{_import_hint(str(exc))}", file=sys.stderr)
            sys.exit(2)
        run(sys.argv[1:])
    except KeyboardInterrupt:
        interrupted()


def _import_hint(message: str) -> str:
    if "pyarrow requires NumPy 2" in message:  # pyarrow 26's wheels refuse numpy 1.x, its metadata allows it
        return ' (beside numpy 1.x: pip install "pyarrow<26")'
    return " (pip install -e . in the clone installs what handdata needs)"


def __getattr__(name: str):
    if name == "app":
        from handdata.cli.app import app

        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["app", "main"]
