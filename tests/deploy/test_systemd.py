"""The systemd units pass ``systemd-analyze verify`` and keep the promised settings."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .paths import DEPLOY

UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
INSTALL_PREFIX = "/opt/rsu/venv"
#: Keys systemd < 254 does not know yet; the units document that they are then ignored.
NEWER_KEYS = ("RestartSteps", "RestartMaxDelaySec")


def _parse(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read(path)
    return cp


def test_units_exist() -> None:
    assert [u.name for u in UNITS] == ["rsu-server.service", "rsu.service"]


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_unit_settings(unit: Path) -> None:
    s = _parse(unit)["Service"]
    # neither service calls sd_notify, so Type=notify / WatchdogSec would break them
    assert s["Type"] == "simple"
    assert "WatchdogSec" not in s
    assert s["Restart"] == "on-failure" and float(s["RestartSec"]) > 0
    assert s["User"] not in ("root", "0")
    for key in ("MemoryMax", "CPUQuota", "NoNewPrivileges", "ProtectSystem", "PrivateTmp"):
        assert key in s, key
    assert s["ProtectSystem"] == "strict"
    assert s["ReadWritePaths"].startswith("/var/lib/")
    assert s["StandardOutput"] == "journal"
    assert s["ExecStart"].startswith(INSTALL_PREFIX + "/bin/")


@pytest.mark.parametrize("unit", UNITS, ids=lambda p: p.name)
def test_systemd_analyze_verify(unit: Path, tmp_path: Path) -> None:
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    # verify checks that ExecStart exists: point the install prefix at this interpreter's
    # environment, where `rsu` and `rsu-server` are installed.
    bindir = Path(sys.executable).parent
    if not (bindir / "rsu").exists() or not (bindir / "rsu-server").exists():
        pytest.skip(f"rsu / rsu-server console scripts not installed in {bindir}")
    copy = tmp_path / unit.name
    copy.write_text(unit.read_text().replace(INSTALL_PREFIX + "/bin", str(bindir)))
    res = subprocess.run(
        [tool, "verify", str(copy)], capture_output=True, text=True, timeout=60, check=False
    )
    lines = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip()]
    unexpected = [ln for ln in lines if not any(f"'{k}'" in ln for k in NEWER_KEYS)]
    assert res.returncode == 0, res.stderr
    assert unexpected == [], "\n".join(unexpected)


def test_verify_catches_a_typo(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key is reported."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed")
    unit = tmp_path / "typo.service"
    unit.write_text(f"[Service]\nTyp=simple\nExecStart={sys.executable} -c pass\n")
    res = subprocess.run(
        [tool, "verify", str(unit)], capture_output=True, text=True, timeout=60, check=False
    )
    assert "Typ" in res.stdout + res.stderr
