"""Benchmarks behind ``rsu bench``; see :mod:`rsu.bench.report` for the output format."""
