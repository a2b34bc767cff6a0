"""The Zenoh JSON5 configs load, have the roles they claim, and — opened on 127.0.0.1 —
route each unit's messages to the archiver of its partition only."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import pytest

from rsu.config import load_config as load_rsu_config
from server.config import load_config as load_server_config

from .paths import DEPLOY

zenoh = pytest.importorskip("zenoh")

ZENOH = DEPLOY / "zenoh"
CONFIGS = sorted(ZENOH.rglob("*.json5"))
ROLES = {
    "rsu-peer.json5": "peer",
    "city/router.json5": "router",
    "city/router-tls.json5": "router",
    "city/rsu-client.json5": "client",
    "city/rsu-client-tls.json5": "client",
}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_every_config_has_a_role() -> None:
    assert sorted(str(p.relative_to(ZENOH)) for p in CONFIGS) == sorted(ROLES)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(ZENOH)))
def test_config_loads_with_its_mode(path: Path) -> None:
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("mode")) == ROLES[str(path.relative_to(ZENOH))]


def test_from_file_rejects_an_unknown_key(tmp_path: Path) -> None:
    """Loading is a real check: a misspelt key fails."""
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", scouting: { multicast: { enabld: true } } }')
    with pytest.raises(zenoh.ZError, match="enabld"):
        zenoh.Config.from_file(str(bad))


def test_tls_configs_use_mutual_tls() -> None:
    for name in ("city/router-tls.json5", "city/rsu-client-tls.json5"):
        conf = zenoh.Config.from_file(str(ZENOH / name))
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["enable_mtls"] is True and tls["root_ca_certificate"]


@pytest.mark.network
def test_city_partitions_route_each_unit_to_one_archiver() -> None:
    """Router + RSU client from the shipped configs (endpoints moved to 127.0.0.1) and one
    subscriber per archiver partition: each sample reaches exactly its partition's one."""
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rconf = zenoh.Config.from_file(str(ZENOH / "city" / "router.json5"))
    rconf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cconf = zenoh.Config.from_file(str(ZENOH / "city" / "rsu-client.json5"))
    cconf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    partitions = {}
    for path in sorted((DEPLOY / "config" / "city").glob("archiver-*.yaml")):
        partitions[path.stem] = load_server_config(path).zenoh.key_expr
    unit_a = load_rsu_config(DEPLOY / "config" / "city" / "rsu-client.yaml").rsu_id
    units = {unit_a: "archiver-district-a", "district-b-004": "archiver-district-b"}
    got: dict[str, list[str]] = {name: [] for name in partitions}
    lock = threading.Lock()
    sessions = []
    try:
        router = zenoh.open(rconf)
        sessions.append(router)
        for name, key in partitions.items():
            aconf = zenoh.Config()
            aconf.insert_json5("mode", '"client"')
            aconf.insert_json5("connect/endpoints", json.dumps([endpoint]))
            aconf.insert_json5("scouting/multicast/enabled", "false")
            s = zenoh.open(aconf)
            sessions.append(s)

            def on_sample(sample: object, name: str = name) -> None:
                with lock:
                    got[name].append(str(sample.key_expr))  # type: ignore[attr-defined]

            s.declare_subscriber(key, on_sample)
        client = zenoh.open(cconf)
        sessions.append(client)
        time.sleep(0.5)  # let the subscriptions propagate through the router
        sent = []
        for n in range(5):
            for unit in units:
                for kind in ("objects", "status"):
                    key = f"rsu/{unit}/{kind}"
                    client.put(key, json.dumps({"seq": n}).encode())
                    sent.append(key)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with lock:
                if sum(len(v) for v in got.values()) >= len(sent):
                    break
            time.sleep(0.05)
        time.sleep(0.2)  # anything duplicated would arrive now
    finally:
        for s in reversed(sessions):
            s.close()
    for unit, owner in units.items():
        mine = [k for k in sent if k.startswith(f"rsu/{unit}/")]
        assert sorted(k for k in got[owner] if k.startswith(f"rsu/{unit}/")) == sorted(mine)
        for other in set(partitions) - {owner}:
            assert not [k for k in got[other] if k.startswith(f"rsu/{unit}/")]
