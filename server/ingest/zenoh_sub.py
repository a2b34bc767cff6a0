"""Zenoh subscriber on ``rsu/**`` feeding the shared pipeline (zenoh-python 1.x API)."""

from __future__ import annotations

import json
import logging
from typing import Any

from server.ingest.pipeline import Pipeline

log = logging.getLogger(__name__)


def zenoh_config(
    mode: str = "peer",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    multicast_scouting: bool = False,
    tls: dict[str, Any] | None = None,
) -> Any:
    """A ``zenoh.Config`` with explicit endpoints (multicast scouting off by default).

    ``tls``: Zenoh's ``transport/link/tls`` section for ``tls/HOST:PORT`` endpoints, e.g.
    ``{"root_ca_certificate": "ca.pem", "listen_certificate": "server.pem",
    "listen_private_key": "server.key"}``.
    """
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


class ZenohSubscriber:
    """Opens a Zenoh session and subscribes to ``key_expr``; samples go to the pipeline.

    The sample's key must be ``rsu/<rsu_id>/<type>`` of the message it carries.
    """

    def __init__(
        self,
        pipeline: Pipeline,
        *,
        mode: str = "peer",
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        key_expr: str = "rsu/**",
        multicast_scouting: bool = False,
        tls: dict[str, Any] | None = None,
    ) -> None:
        self.pipeline = pipeline
        self.tls = dict(tls or {})
        self.mode = mode
        self.listen = list(listen or [])
        self.connect = list(connect or [])
        self.key_expr = key_expr
        self.multicast_scouting = multicast_scouting
        self.samples = 0
        self._session: Any = None
        self._sub: Any = None

    def start(self) -> ZenohSubscriber:
        import zenoh

        conf = zenoh_config(self.mode, self.listen, self.connect, self.multicast_scouting, self.tls)
        self._session = zenoh.open(conf)
        self._sub = self._session.declare_subscriber(self.key_expr, self._on_sample)
        log.info(
            "Zenoh %s subscribed to %s (listen %s, connect %s)",
            self.mode,
            self.key_expr,
            self.listen,
            self.connect,
        )
        return self

    def _on_sample(self, sample: Any) -> None:
        # Runs on a Zenoh thread: the pipeline never raises, so neither does this.
        self.samples += 1
        try:
            payload = sample.payload.to_bytes()
            key = str(sample.key_expr)
        except Exception as exc:  # a broken sample must not kill the callback thread
            self.pipeline.reject("bad_sample", repr(exc))
            return
        self.pipeline.handle_payload(payload, "zenoh", key=key)

    def stop(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
            self._sub = None
        if self._session is not None:
            self._session.close()
            self._session = None
