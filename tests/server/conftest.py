"""Fixtures of the server tests: a BackOffice on a temporary archive, loopback only."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from server.config import config_from_dict
from server.service import BackOffice


def make_config(tmp_path: Path, **sections: dict) -> object:
    doc: dict = {
        "archive": {"path": str(tmp_path / "archive"), "flush_interval_s": 0.05},
        "udp": {"enabled": False, "host": "127.0.0.1", "port": 0},
        "http": {"host": "127.0.0.1", "port": 0},
    }
    for name, values in sections.items():
        doc.setdefault(name, {}).update(values)
    return config_from_dict(doc)


@pytest.fixture
def backoffice(tmp_path: Path) -> Iterator[BackOffice]:
    bo = BackOffice(make_config(tmp_path, auth={"write_tokens": ["w-token"]}))
    bo.start()
    try:
        yield bo
    finally:
        bo.stop()
