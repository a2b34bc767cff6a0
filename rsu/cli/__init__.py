"""Command-line interface of the edge unit (``rsu ...``)."""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Iterable


def register_modules(sub: argparse._SubParsersAction, package: str, names: Iterable[str]) -> None:
    """Call ``register(sub)`` of each module ``<package>.<name>`` that this build has.

    A module missing from the build is skipped (so a subcommand can land later); any other
    import error propagates.
    """
    for name in names:
        try:
            module = importlib.import_module(f"{package}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"{package}.{name}":
                continue
            raise
        module.register(sub)
