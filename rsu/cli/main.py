"""Entry point of the ``rsu`` command.

Each subcommand lives in its own module ``rsu.cli.<name>`` exposing
``register(subparsers)``; heavy imports (cv2, onnxruntime, zenoh) happen inside the
command functions so that ``rsu --help`` stays instant.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence

from calibration.errors import CalibrationError
from keypoints.errors import KeypointError
from rsu.cli import register_modules
from rsu.errors import RsuError

log = logging.getLogger(__name__)

#: Subcommand modules in the order ``--help`` lists them.
SUBCOMMANDS: tuple[str, ...] = (
    "calibrate",
    "simulate",
    "keypoints",
    "detector",
    "run",
    "demo",
    "bench",
    "doctor",
)


class CliError(RsuError):
    """A command-line argument that cannot be used; the message names it."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rsu",
        description="Roadside unit: self-calibrating traffic camera, safety warnings, back-haul.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register_modules(sub, "rsu.cli", SUBCOMMANDS)
    return parser


def configure_logging(verbosity: int) -> None:
    level = logging.WARNING - 10 * min(verbosity, 2)
    logging.basicConfig(
        level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr
    )


def emit_json(document: object) -> None:
    """Write one JSON document to stdout (the contract for every ``--json`` output)."""
    json.dump(document, sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    try:
        result = args.func(args)
    except (
        RsuError, CalibrationError, KeypointError, FileNotFoundError, json.JSONDecodeError
    ) as exc:
        print(f"rsu {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
