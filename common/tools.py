"""The researcher's tools: `coop eval`, `coop status`, `coop plot` (registered into the `coop` parser)."""

from __future__ import annotations


def add_parsers(sub) -> None:
    """Register the tool subcommands; each sets `func` to a callable taking the parsed args."""
