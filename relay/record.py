"""Command module: filled in by its issue (see relay/cli.py for the interface)."""

from __future__ import annotations

import argparse
import sys


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Add this command's options."""


def run(args: argparse.Namespace) -> int:
    """Run the command; the exit code."""
    print("not implemented yet", file=sys.stderr)
    return 2
