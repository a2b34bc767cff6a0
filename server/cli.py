"""``rsu-server``: the back office (DESIGN.md "CLI (contract)").

``rsu-server [--config FILE.yaml] [--archive DIR] [--udp-port P] [--http-port Q]
[--zenoh-listen ENDPOINT]`` — flags override the config file; with no file the defaults
serve UDP 5005 and HTTP 8080 into ./archive.

``rsu-server validate --archive DIR --rsu ID --hour YYYY-MM-DDTHH [--detector SPEC]
[--json]`` — an offline tool (not part of the serving process): re-runs a detector on the
hour's archived snapshots and reports agreement with the archived rows (see
:mod:`server.validate`). It needs the edge runtime (cv2, onnxruntime, a detector model),
installed with the same distribution here.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from rsu.errors import RsuError
from server.config import ServerConfig, load_config

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rsu-server",
        description="RSU back office: UDP/Zenoh/HTTP ingest, hourly CSV archive, REST API.",
        epilog="Offline validation of archived results: rsu-server validate --help",
    )
    p.add_argument("--config", type=Path, help="YAML config file (flags override it)")
    p.add_argument("--archive", type=Path, help="archive root directory")
    p.add_argument("--udp-port", type=int, help="UDP ingest port (0: any free port)")
    p.add_argument("--http-port", type=int, help="REST API / dashboard port")
    p.add_argument("--host", help="bind address for UDP and HTTP (default 0.0.0.0)")
    p.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help="enable the Zenoh subscriber listening on ENDPOINT, e.g. tcp/0.0.0.0:7447",
    )
    p.add_argument(
        "--zenoh-connect", action="append", metavar="ENDPOINT", help="Zenoh endpoint to connect to"
    )
    p.add_argument(
        "--write-token", action="append", help="bearer token for HTTP ingest (repeatable)"
    )
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    return p


def resolve_config(args: argparse.Namespace) -> ServerConfig:
    """The config file (or defaults) with the command-line flags applied on top."""
    cfg = load_config(args.config) if args.config else ServerConfig()
    doc = cfg.model_dump()
    if args.archive is not None:
        doc["archive"]["path"] = args.archive
    if args.udp_port is not None:
        doc["udp"]["port"] = args.udp_port
    if args.http_port is not None:
        doc["http"]["port"] = args.http_port
    if args.host is not None:
        doc["udp"]["host"] = doc["http"]["host"] = args.host
    if args.zenoh_listen:
        doc["zenoh"]["enabled"] = True
        doc["zenoh"]["listen"] = args.zenoh_listen
    if args.zenoh_connect:
        doc["zenoh"]["enabled"] = True
        doc["zenoh"]["connect"] = args.zenoh_connect
    if args.write_token:
        doc["auth"]["write_tokens"] = list(doc["auth"]["write_tokens"]) + args.write_token
    from server.config import config_from_dict

    return config_from_dict(doc)


def build_validate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rsu-server validate",
        description=(
            "Offline: re-run a detector on one hour of an RSU's archived snapshots and "
            "report agreement (counts, pixel and metre differences) with the archived rows. "
            "Needs the edge runtime (cv2, onnxruntime, a detector model)."
        ),
    )
    p.add_argument(
        "--archive",
        type=Path,
        default=Path("archive"),
        help="archive root directory (default ./archive)",
    )
    p.add_argument("--rsu", required=True, help="RSU id")
    p.add_argument("--hour", required=True, help="UTC hour, YYYY-MM-DDTHH")
    p.add_argument(
        "--detector",
        default="fastestdet",
        help="KIND[:MODEL]: fastestdet[:PATH] (else $RSU_FASTESTDET_MODEL) or yolo:PATH",
    )
    p.add_argument(
        "--ts-tolerance",
        type=float,
        default=0.05,
        metavar="S",
        help="largest snapshot/frame ts difference, s (default 0.05)",
    )
    p.add_argument(
        "--box-margin",
        type=float,
        default=0.25,
        metavar="FRAC",
        help="pairing gate: box grown by FRAC of its size per side (default 0.25)",
    )
    p.add_argument(
        "--position-tolerance",
        type=float,
        default=2.5,
        metavar="M",
        help="position agreement tolerance, m (default 2.5)",
    )
    p.add_argument(
        "--max-snapshots",
        type=int,
        metavar="N",
        help="validate at most N snapshots, evenly spread over the hour",
    )
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    return p


def validate_main(argv: Sequence[str]) -> int:
    """``rsu-server validate ...``; exit 0 with a report, 2 on a bad input (named)."""
    args = build_validate_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    # Imported here so that the serving path never loads the validation module.
    from server.validate import Tolerances, format_report, validate

    try:
        report = validate(
            args.archive,
            args.rsu,
            args.hour,
            detector=args.detector,
            tolerances=Tolerances(args.ts_tolerance, args.box_margin, args.position_tolerance),
            max_snapshots=args.max_snapshots,
        )
    except (RsuError, OSError) as exc:
        print(f"rsu-server validate: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        json.dump(report, sys.stdout, indent=2, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(format_report(report))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    # A leading "validate" picks the offline tool; anything else serves, exactly as before
    # (subcommand dispatch by hand keeps `rsu-server --archive DIR ...` unchanged).
    if argv[:1] == ["validate"]:
        return validate_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO - 10 * min(args.verbose, 1),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        config = resolve_config(args)
        from server.service import BackOffice

        bo = BackOffice(config)
        bo.start()
    except (RsuError, OSError) as exc:
        print(f"rsu-server: error: {exc}", file=sys.stderr)
        return 2
    try:
        udp = f"UDP {bo.udp.port}" if bo.udp else "UDP off"
        print(f"rsu-server: archive {config.archive.path}, {udp}", file=sys.stderr, flush=True)
        # uvicorn handles SIGTERM while serving, then re-raises it once it has stopped: a
        # no-op handler lets that re-raise fall through to the orderly shutdown below.
        signal.signal(signal.SIGTERM, lambda *_: None)
        bo.serve_http()  # until SIGINT/SIGTERM
    except KeyboardInterrupt:
        pass
    finally:
        bo.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
