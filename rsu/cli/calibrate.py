"""``rsu calibrate points|vehicles``: camera calibration from the command line.

The two solvers live in their own modules (``calibrate_points``, ``calibrate_vehicles``);
this module only groups them under one subcommand.
"""

from __future__ import annotations

import argparse
import importlib


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("calibrate", help="calibrate the camera (points or vehicles)")
    cal_sub = parser.add_subparsers(dest="calibrate", metavar="METHOD")
    cal_sub.required = True
    for name in ("calibrate_points", "calibrate_vehicles"):
        try:
            module = importlib.import_module(f"rsu.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"rsu.cli.{name}":
                continue
            raise
        module.register(cal_sub)
