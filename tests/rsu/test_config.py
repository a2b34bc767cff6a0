"""Edge configuration: defaults, YAML loading, errors naming the field, overrides."""

from __future__ import annotations

import pytest

from rsu.config import RsuConfig, apply_overrides, load_config, validate_config
from rsu.errors import ConfigError


def test_defaults_are_valid() -> None:
    cfg = load_config(None)
    assert cfg.rsu_id == "rsu-1" and cfg.detector.spec == "motion"
    assert cfg.storage.retention_h == 6.0  # the seed's six hours
    assert cfg.safety.ttc_warning_s == 3.0 and cfg.safety.ttc_critical_s == 1.5


def test_yaml_file(tmp_path) -> None:
    p = tmp_path / "rsu.yaml"
    p.write_text(
        "rsu_id: pole-17\n"
        "source: {uri: rtsp://cam/stream}\n"
        "udp:\n  targets: [{host: 127.0.0.1, port: 9000}]\n"
        "calibration:\n  mode: fixed\n  fixed: {f_px: 900, height_m: 7.5, tilt_deg: 15}\n"
    )
    cfg = load_config(p)
    assert cfg.rsu_id == "pole-17" and cfg.udp.targets[0].port == 9000
    assert cfg.calibration.fixed.f_px == 900


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({"detector": {"conf_threshold": 1.5}}, "detector.conf_threshold"),
        ({"detektor": {}}, "detektor"),
        ({"rsu_id": "bad id!"}, "rsu_id"),
        ({"udp": {"targets": [{"host": "x", "port": 70000}]}}, "udp.targets.0.port"),
        ({"calibration": {"mode": "fixed"}}, "calibration.fixed"),
        ({"safety": {"ttc_warning_s": -1}}, "safety.ttc_warning_s"),
    ],
)
def test_errors_name_the_field(doc, field) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate_config(doc)


def test_bad_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "none.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(p)
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)


def test_overrides_revalidate() -> None:
    cfg = apply_overrides(RsuConfig(), {"source.uri": "clip.mp4", "detector.spec": None})
    assert cfg.source.uri == "clip.mp4" and cfg.detector.spec == "motion"
    with pytest.raises(ConfigError, match="command line"):
        apply_overrides(cfg, {"metrics.port": 99999})
