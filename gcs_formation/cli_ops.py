"""Subcommands of the one-command SITL run and of the operator's bus: `run`, `wind`,
`trajectory publish`, `formation set`, `status`, `land`, `hold`, `resume`."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def add_commands(sub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    """Register this module's subcommands on the `gcs-formation` parser."""
