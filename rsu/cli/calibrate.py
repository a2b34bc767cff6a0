"""``rsu calibrate points|vehicles``: camera calibration from the command line.

The two solvers live in their own modules (``calibrate_points``, ``calibrate_vehicles``);
this module only groups them under one subcommand.
"""

from __future__ import annotations

import argparse

from rsu.cli import register_modules


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("calibrate", help="calibrate the camera (points or vehicles)")
    cal_sub = parser.add_subparsers(dest="calibrate", metavar="METHOD")
    cal_sub.required = True
    register_modules(cal_sub, "rsu.cli", ("calibrate_points", "calibrate_vehicles"))
