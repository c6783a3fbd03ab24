"""What every flight command of the command line shares: the scenario it flies, the summary it prints."""

from __future__ import annotations

import argparse
import json
import sys

from gcs_formation.control.registry import DEFAULT_CONTROLLER
from gcs_formation.scenario.model import Scenario
from gcs_formation.scenario.parse import load_with_formation


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    """The scenario a command flies: `--scenario` with `--followers`, `--frame`, `--controller` and `--command` applied;
    warns (stderr) where the HOSM gains break its convergence condition."""
    scenario = load_with_formation(args)
    if args.frame:
        scenario = scenario.with_frame(args.frame)
    if getattr(args, "controller", None):  # the hook of cli_study: every path flies scenario.controller
        scenario = scenario.with_controller(args.controller)
    if getattr(args, "command_level", None):
        scenario = scenario.with_command(args.command_level)
    if scenario.controller != DEFAULT_CONTROLLER:
        return scenario  # the HOSM gain check concerns the HOSM only
    for v in scenario.vehicles:
        for warning in v.gains.hosm_violations():
            print(f"gcs-formation: warning: system id {v.sysid}: {warning}", file=sys.stderr)
    return scenario


def print_summary(summary: dict, as_json: bool) -> None:
    from gcs_formation.log.metrics import format_summary

    if as_json:
        print(json.dumps(summary))
    else:
        print(format_summary(summary))
