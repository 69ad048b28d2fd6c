"""`coop status` (in progress)."""

from __future__ import annotations

import argparse

HELP = "Live view of a running job."


def add_parser(sub) -> argparse.ArgumentParser:
    return sub.add_parser("status", help=HELP, description=HELP)


def run(args: argparse.Namespace) -> int:
    return 1
