"""Server config: defaults work, unknown or out-of-range fields are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from rsu.errors import ConfigError
from server.config import ServerConfig, config_from_dict, load_config


def test_defaults_need_no_file() -> None:
    cfg = ServerConfig()
    assert (cfg.udp.port, cfg.http.port, cfg.zenoh.enabled) == (5005, 8080, False)
    assert not cfg.auth.signed_required


def test_every_field_is_described() -> None:
    for section in ServerConfig.model_fields.values():
        for name, field in section.annotation.model_fields.items():
            assert field.description, name


def test_keys_and_signing(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("auth:\n  hmac_keys:\n    rsu-1: secret\n    rsu-2: 'hex:00ff'\n")
    cfg = load_config(p)
    assert cfg.auth.keys_bytes() == {"rsu-1": b"secret", "rsu-2": b"\x00\xff"}
    assert cfg.auth.signed_required


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"udp": {"port": -1}}, "udp.port"),
        ({"archive": {"flush_interval_s": 0}}, "archive.flush_interval_s"),
        ({"zenoh": {"mode": "router"}}, "zenoh.mode"),
        ({"auth": {"hmac_keys": {"bad id": "x"}}}, "auth.hmac_keys"),
        ({"auth": {"hmac_keys": {"a": "hex:zz"}}}, "auth.hmac_keys"),
        ({"extra": 1}, "extra"),
    ],
)
def test_bad_values_name_the_field(doc: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict(doc)
    assert field in str(info.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("udp: [unclosed")
    with pytest.raises(ConfigError):
        load_config(bad)
    bad.write_text("- a list\n")
    with pytest.raises(ConfigError):
        load_config(bad)
