"""Subcommands of the controller comparison and robustness studies: `study`."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def add_commands(sub: argparse._SubParsersAction, common: Callable[[argparse.ArgumentParser], None]) -> None:
    """Register this module's subcommands on the `gcs-formation` parser."""
