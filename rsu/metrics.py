"""A small HTTP endpoint for Prometheus metrics (``/metrics``) and ``/healthz``.

The service registers callables returning current values; the endpoint formats them in
the Prometheus text exposition format on each scrape, so nothing is computed when nobody
asks. It binds 127.0.0.1 by default (an edge box should not expose it to the road side).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

log = logging.getLogger(__name__)

Gauge = Callable[[], "float | dict[str, float]"]


class MetricsRegistry:
    """Named gauges: a value, or a dict of label value → number (one label, ``stage``...)."""

    def __init__(self, prefix: str = "rsu_") -> None:
        self.prefix = prefix
        self._gauges: dict[str, tuple[str, str, Gauge]] = {}
        self.health: Callable[[], tuple[bool, dict[str, object]]] = lambda: (True, {})

    def gauge(self, name: str, help_text: str, fn: Gauge, label: str = "name") -> None:
        self._gauges[name] = (help_text, label, fn)

    def render(self) -> str:
        lines = []
        for name, (help_text, label, fn) in sorted(self._gauges.items()):
            full = self.prefix + name
            try:
                value = fn()
            except Exception as exc:  # a broken gauge must not break the scrape
                log.debug("gauge %s failed: %s", name, exc)
                continue
            lines.append(f"# HELP {full} {help_text}")
            lines.append(f"# TYPE {full} gauge")
            if isinstance(value, dict):
                for k, v in sorted(value.items()):
                    lines.append(f'{full}{{{label}="{k}"}} {float(v):.6g}')
            else:
                lines.append(f"{full} {float(value):.6g}")
        return "\n".join(lines) + "\n"


class MetricsServer:
    """Serves a :class:`MetricsRegistry` on ``host:port`` from a daemon thread."""

    def __init__(self, registry: MetricsRegistry, host: str = "127.0.0.1", port: int = 0):
        reg = registry

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if self.path.split("?")[0] == "/metrics":
                    body, status, ctype = reg.render().encode(), 200, "text/plain; version=0.0.4"
                elif self.path.split("?")[0] == "/healthz":
                    ok, detail = reg.health()
                    body = json.dumps({"ok": ok, **detail}).encode()
                    status, ctype = (200 if ok else 503), "application/json"
                else:
                    body, status, ctype = b"not found\n", 404, "text/plain"
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, fmt: str, *args: object) -> None:
                log.debug("metrics: " + fmt, *args)

        self._httpd = ThreadingHTTPServer((host, port), Handler)
        self.port = self._httpd.server_address[1]
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="metrics",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()
