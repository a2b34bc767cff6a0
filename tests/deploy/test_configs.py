"""The example configs validate against their schemas, list every field, and say what each
field is for; the city archivers' partitions are disjoint."""

from __future__ import annotations

import re
import typing
from pathlib import Path

import pytest
import yaml
from pydantic import BaseModel

from rsu.config import RsuConfig
from rsu.config import load_config as load_rsu_config
from server.config import ServerConfig
from server.config import load_config as load_server_config

from .paths import DEPLOY

RSU_EXAMPLE = DEPLOY / "config" / "rsu.example.yaml"
SERVER_EXAMPLE = DEPLOY / "config" / "server.example.yaml"
CITY = DEPLOY / "config" / "city"
ARCHIVERS = sorted(CITY.glob("archiver-*.yaml"))
_KEY = re.compile(r"^(\s*)(?:- )?([A-Za-z_][A-Za-z0-9_-]*):(.*)$")


def _submodel(annotation: object) -> type[BaseModel] | None:
    """The pydantic model inside ``annotation`` (Model, Model | None, list[Model])."""
    stack = [annotation]
    while stack:
        a = stack.pop()
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a
        stack.extend(typing.get_args(a))
    return None


def missing_fields(model: type[BaseModel], doc: object, prefix: str = "") -> list[str]:
    """Dotted names of the schema's fields absent from ``doc`` (lists: their first item)."""
    if isinstance(doc, list):
        return missing_fields(model, doc[0], prefix) if doc else [prefix + "[0]"]
    if not isinstance(doc, dict):
        return [prefix.rstrip(".") or "(top level)"]
    out = []
    for name, field in model.model_fields.items():
        if name not in doc:
            out.append(prefix + name)
            continue
        sub = _submodel(field.annotation)
        if sub is not None and doc[name] is not None:
            out.extend(missing_fields(sub, doc[name], f"{prefix}{name}."))
    return out


def uncommented_keys(text: str) -> list[str]:
    """Keys holding a value (not section headers) with no comment on or just above them."""
    lines = text.splitlines()
    out = []
    for i, line in enumerate(lines):
        m = _KEY.match(line)
        if not m or line.lstrip().startswith("#"):
            continue
        indent, key, rest = m.groups()
        if not rest.strip():  # a header when the next content line is a nested mapping
            nxt = next((ln for ln in lines[i + 1 :] if ln.strip()), "")
            deeper = len(nxt) - len(nxt.lstrip()) > len(indent)
            if deeper and not nxt.lstrip().startswith("- ") and not nxt.lstrip().startswith("#"):
                continue
            if deeper and nxt.lstrip().startswith("#"):
                continue
        if "#" in rest:
            continue
        prev = lines[i - 1].strip() if i else ""
        if not prev.startswith("#"):
            out.append(f"line {i + 1}: {key}")
    return out


def test_rsu_example_validates_and_lists_every_field() -> None:
    cfg = load_rsu_config(RSU_EXAMPLE)
    assert isinstance(cfg, RsuConfig)
    doc = yaml.safe_load(RSU_EXAMPLE.read_text())
    assert missing_fields(RsuConfig, doc) == []
    # the example really sets values (not just the defaults)
    assert cfg.rsu_id == "district-a-001"
    assert cfg.metrics.port == 9100  # the container and systemd health checks use it
    # the server accepts a signed message only when its key id is its rsu_id
    assert cfg.security.key_id == cfg.rsu_id


def test_server_example_validates_and_lists_every_field() -> None:
    cfg = load_server_config(SERVER_EXAMPLE)
    assert isinstance(cfg, ServerConfig)
    doc = yaml.safe_load(SERVER_EXAMPLE.read_text())
    assert missing_fields(ServerConfig, doc) == []
    # the HMAC secret and the ingest token match the RSU example's
    rsu = load_rsu_config(RSU_EXAMPLE)
    assert rsu.rsu_id in cfg.auth.hmac_keys
    assert rsu.backhaul.token in cfg.auth.write_tokens


@pytest.mark.parametrize(
    "path", [RSU_EXAMPLE, SERVER_EXAMPLE, *sorted(CITY.glob("*.yaml"))], ids=lambda p: p.name
)
def test_every_field_is_commented(path: Path) -> None:
    assert uncommented_keys(path.read_text()) == []


def test_comment_checker_finds_a_bare_field() -> None:
    text = "# a\nsource:\n  # the uri\n  uri: x\n  sim_seed: 0\n"
    assert uncommented_keys(text) == ["line 5: sim_seed"]


def test_missing_fields_names_what_is_absent() -> None:
    assert "source.backoff_max_s" in missing_fields(RsuConfig, {"source": {"uri": "x"}})


def test_city_configs_validate() -> None:
    assert len(ARCHIVERS) >= 2
    for path in ARCHIVERS:
        cfg = load_server_config(path)
        assert cfg.zenoh.enabled and cfg.zenoh.mode == "client"
    rsu = load_rsu_config(CITY / "rsu-client.yaml")
    assert rsu.zenoh.mode == "client" and rsu.zenoh.connect
    assert rsu.security.key_id == rsu.rsu_id


def test_archiver_partitions_are_disjoint_and_cover_the_city_unit() -> None:
    zenoh = pytest.importorskip("zenoh")
    keys = [zenoh.KeyExpr(load_server_config(p).zenoh.key_expr) for p in ARCHIVERS]
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            assert not a.intersects(b), f"{a} and {b} overlap: messages would be archived twice"
    for rsu_id in (load_rsu_config(CITY / "rsu-client.yaml").rsu_id, "district-b-001"):
        for kind in ("objects", "warnings", "calibration", "status"):
            sample = zenoh.KeyExpr(f"rsu/{rsu_id}/{kind}")
            owners = [str(k) for k in keys if k.intersects(sample)]
            assert len(owners) == 1, f"{sample} is archived by {owners}"
