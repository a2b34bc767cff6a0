"""Shared fixtures: the real data in ../shared/data (skipped with a reason when absent)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("RSU_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path of ../shared/data; tests using it skip when it is not beside the checkout."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA} (set RSU_SHARED_DATA)")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def no_detect_ahead_thread_outlives_its_test():
    """The edge service's detect-ahead worker must end with its service: a leaked one
    spinning in a source's reconnect loop starves every later test of CPU."""
    import threading
    import time

    yield
    end = time.monotonic() + 6.0
    while time.monotonic() < end:
        alive = [t for t in threading.enumerate() if t.name == "detect-ahead" and t.is_alive()]
        if not alive:
            return
        time.sleep(0.05)
    pytest.fail(f"{len(alive)} detect-ahead worker thread(s) still running after the test")
