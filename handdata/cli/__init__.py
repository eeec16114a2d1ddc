"""The `handdata` command (DESIGN.md §3)."""

from handdata.cli.app import app, main

__all__ = ["app", "main"]
