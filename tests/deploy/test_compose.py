"""deploy/compose.yaml parses, builds existing Dockerfile targets and mounts files that
exist."""

from __future__ import annotations

import re

import yaml

from .paths import DEPLOY, REPO
from .test_dockerfile import stages

COMPOSE = DEPLOY / "compose.yaml"


def test_compose_services_and_targets() -> None:
    doc = yaml.safe_load(COMPOSE.read_text())
    services = doc["services"]
    assert {"zenoh-router", "rsu-server"} <= set(services)
    targets = set(stages((REPO / "Dockerfile").read_text()))
    built = {}
    for name, svc in services.items():
        build = svc.get("build")
        if build:
            assert (COMPOSE.parent / build["context"] / build["dockerfile"]).resolve() == (
                REPO / "Dockerfile"
            )
            assert build["target"] in targets, f"{name}: no Dockerfile target {build['target']}"
            built[svc["image"]] = build["target"]
    assert built == {"rsu-server:latest": "server"}
    for name, svc in services.items():
        image = svc["image"]
        assert image in built or not image.startswith("rsu-"), f"{name}: {image} is not built"


def test_compose_mounts_exist() -> None:
    doc = yaml.safe_load(COMPOSE.read_text())
    for name, svc in doc["services"].items():
        for vol in svc.get("volumes", []):
            src = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", vol).split(":")[0]
            if src.startswith("."):
                assert (COMPOSE.parent / src).is_file(), f"{name}: {src} does not exist"
            else:
                assert src in doc.get("volumes", {}), f"{name}: undeclared volume {src}"


def test_server_in_compose_reaches_the_router_by_its_service_name() -> None:
    from server.config import load_config

    cfg = load_config(DEPLOY / "config" / "server.example.yaml")
    assert cfg.zenoh.connect == ["tcp/zenoh-router:7447"]
