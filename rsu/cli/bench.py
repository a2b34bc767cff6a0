"""``rsu bench NAME``: benchmarks that print a table, or one JSON document with ``--json``.

Each benchmark is a module ``rsu.bench.<name>`` exposing ``register(subparsers)``; a name
missing from this build is simply not offered.
"""

from __future__ import annotations

import argparse

from rsu.cli import register_modules

BENCHMARKS: tuple[str, ...] = ("calibration", "sim", "keypoints", "pipeline", "server")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark (table, or --json)")
    bench_sub = parser.add_subparsers(dest="bench", metavar="BENCHMARK")
    bench_sub.required = True
    register_modules(bench_sub, "rsu.bench", BENCHMARKS)
