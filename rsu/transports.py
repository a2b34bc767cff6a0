"""Publishing messages to nearby vehicles and the back office: Zenoh and UDP.

Both publishers take validated :mod:`rsu.messages` models, encode them (JSON by default,
CBOR as an option), wrap them in an HMAC-SHA256 envelope when a key is configured, and
send them. UDP payloads larger than the MTU are split into numbered chunks
(:func:`rsu.messages.split_datagram`) that receivers reassemble.

The pipeline never waits on the network: :class:`PublishQueue` hands messages to a worker
thread through a bounded queue and, when the network falls behind, drops the *oldest*
queued message (a vehicle wants the newest position) and counts it.

Zenoh also answers ``rsu/<id>/nearby?lat=..;lon=..;radius=..`` queries with only the
objects and warnings within ``radius`` metres of the asking vehicle.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from rsu.errors import ConfigError
from rsu.messages import (
    Format,
    Message,
    ObjectsMessage,
    WarningsMessage,
    encode,
    sign,
    split_datagram,
    zenoh_key,
)

log = logging.getLogger(__name__)

#: Largest UDP payload that crosses a standard Ethernet path without IP fragmentation
#: (1500 − 20 IPv4 − 8 UDP), minus room for tunnels/VPN headers.
DEFAULT_MTU = 1400


class Publisher(Protocol):
    def publish(self, message: Message) -> None: ...
    def close(self) -> None: ...


@dataclass
class Signer:
    """Encodes a message and wraps it in the HMAC envelope when ``key`` is set."""

    fmt: Format = "json"
    key: bytes | None = None
    key_id: str = "k1"

    def payload(self, message: Message) -> bytes:
        data = encode(message, self.fmt)
        return sign(data, self.key, self.key_id) if self.key else data


class UdpPublisher:
    """Sends each message to every target as one datagram, or as chunks over the MTU.

    Args:
        targets: (host, port) pairs; unicast, multicast (224.0.0.0/4, ff00::/8) or the
            broadcast address.
        mtu: largest datagram payload, bytes.
        multicast_ttl: hop limit for multicast targets.
    """

    def __init__(
        self,
        targets: Sequence[tuple[str, int]],
        *,
        signer: Signer | None = None,
        mtu: int = DEFAULT_MTU,
        multicast_ttl: int = 1,
    ) -> None:
        if not targets:
            raise ConfigError("udp.targets: at least one host:port is needed")
        if not 64 <= mtu <= 65000:
            raise ConfigError(f"udp.mtu: must be within 64..65000, got {mtu}")
        self.signer = signer or Signer()
        self.mtu = mtu
        self._targets: list[tuple[socket.socket, tuple[Any, ...]]] = []
        self._socks: dict[int, socket.socket] = {}
        self._msg_id = 0
        self.sent_datagrams = 0
        self.send_errors = 0
        for host, port in targets:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            if not infos:
                raise ConfigError(f"udp.targets: cannot resolve {host!r}")
            family, _, _, _, addr = infos[0]
            sock = self._socks.get(family)
            if sock is None:
                sock = socket.socket(family, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 * 1024 * 1024)
                self._socks[family] = sock
            ip = ipaddress.ip_address(addr[0])
            if ip.is_multicast:
                if family == socket.AF_INET:
                    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, multicast_ttl)
                else:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_MULTICAST_HOPS,
                                    multicast_ttl)
            elif family == socket.AF_INET and (str(ip).endswith(".255")):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._targets.append((sock, addr))

    def datagrams(self, message: Message) -> list[bytes]:
        """The datagrams that :meth:`publish` sends for ``message``."""
        data = self.signer.payload(message)
        if len(data) <= self.mtu:
            return [data]
        self._msg_id = (self._msg_id + 1) & 0xFFFFFFFF
        return split_datagram(data, self.mtu, self._msg_id)

    def publish(self, message: Message) -> None:
        for dgram in self.datagrams(message):
            for sock, addr in self._targets:
                try:
                    sock.sendto(dgram, addr)
                    self.sent_datagrams += 1
                except OSError as exc:  # unreachable network: count, never raise
                    self.send_errors += 1
                    log.debug("udp send to %s failed: %s", addr, exc)

    def close(self) -> None:
        for sock in self._socks.values():
            sock.close()


def zenoh_config(
    mode: str = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
    config_file: str | None = None,
) -> Any:
    """A ``zenoh.Config`` for ``mode`` (peer|client|router) and explicit endpoints."""
    import json

    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"zenoh.mode: must be peer, client or router, got {mode!r}")
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    return conf


def haversine_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance, m (mean Earth radius; ample for a 'nearby' radius)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6_371_008.8 * math.asin(min(1.0, math.sqrt(a)))


def nearby(
    objects: ObjectsMessage | None,
    warnings: WarningsMessage | None,
    lat: float,
    lon: float,
    radius_m: float,
) -> tuple[ObjectsMessage | None, WarningsMessage | None]:
    """The objects within ``radius_m`` of (lat, lon) and the warnings involving them."""
    near_obj = None
    ids: set[int] = set()
    if objects is not None:
        keep = [
            o for o in objects.objects
            if o.lat is not None and o.lon is not None
            and haversine_m(lat, lon, o.lat, o.lon) <= radius_m
        ]
        ids = {o.id for o in keep}
        near_obj = objects.model_copy(update={"objects": keep})
    near_warn = None
    if warnings is not None:
        keep_w = [
            w for w in warnings.warnings
            if ids.intersection(w.objects)
            or (w.lat is not None and w.lon is not None
                and haversine_m(lat, lon, w.lat, w.lon) <= radius_m)
        ]
        near_warn = warnings.model_copy(update={"warnings": keep_w})
    return near_obj, near_warn


def parse_nearby_parameters(params: str) -> tuple[float, float, float]:
    """``lat=..;lon=..;radius=..`` (``&`` also accepted) → (lat, lon, radius_m)."""
    values: dict[str, str] = {}
    for part in params.replace("&", ";").split(";"):
        if "=" in part:
            k, v = part.split("=", 1)
            values[k.strip()] = v.strip()
    try:
        lat, lon = float(values["lat"]), float(values["lon"])
        radius = float(values.get("radius", "200"))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"nearby query needs numeric lat, lon[, radius]: {params!r}") from exc
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and 0 < radius <= 5000):
        raise ValueError(f"nearby query out of range: {params!r}")
    return lat, lon, radius


class ZenohPublisher:
    """Publishes on ``rsu/<id>/<type>`` and answers ``rsu/<id>/nearby`` queries.

    Args:
        rsu_id: this unit's id.
        config: a ``zenoh.Config`` (see :func:`zenoh_config`).
        latest: callable returning the latest (objects, warnings) messages, for queries.
    """

    def __init__(
        self,
        rsu_id: str,
        config: Any,
        *,
        signer: Signer | None = None,
        latest: Callable[[], tuple[ObjectsMessage | None, WarningsMessage | None]] | None = None,
    ) -> None:
        import zenoh

        self.rsu_id = rsu_id
        self.signer = signer or Signer()
        self._session = zenoh.open(config)
        self._pubs: dict[str, Any] = {}
        self._latest = latest
        self._queryable = None
        self.queries_answered = 0
        if latest is not None:
            self._queryable = self._session.declare_queryable(
                f"rsu/{rsu_id}/nearby", self._on_query
            )

    def _on_query(self, query: Any) -> None:
        try:
            lat, lon, radius = parse_nearby_parameters(str(query.parameters))
        except ValueError as exc:
            query.reply_err(str(exc).encode())
            return
        assert self._latest is not None
        objs, warns = nearby(*self._latest(), lat, lon, radius)
        for msg in (objs, warns):
            if msg is not None:
                query.reply(str(query.key_expr), self.signer.payload(msg))
        self.queries_answered += 1

    def publish(self, message: Message) -> None:
        key = zenoh_key(message)
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self._session.declare_publisher(key)
        pub.put(self.signer.payload(message))

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing a session twice is harmless
            self._session.close()


@dataclass
class QueueStats:
    published: int = 0
    dropped: int = 0
    errors: int = 0
    depth_max: int = 0
    per_publisher_errors: dict[str, int] = field(default_factory=dict)
    #: put → handed to every publisher, ms (the newest 10 000 messages).
    delays_ms: deque[float] = field(default_factory=lambda: deque(maxlen=10_000))


class PublishQueue:
    """Non-blocking fan-out of messages to publishers from a worker thread.

    ``put`` never blocks: when ``maxsize`` messages are waiting the oldest is dropped and
    counted in ``stats.dropped``.
    """

    def __init__(self, publishers: Sequence[Publisher], maxsize: int = 256) -> None:
        self.publishers = list(publishers)
        self.stats = QueueStats()
        self._q: queue.Queue[tuple[float, Message, Callable[[float], None] | None] | None] = (
            queue.Queue(maxsize=maxsize)
        )
        self._thread = threading.Thread(target=self._run, name="publish", daemon=True)
        self._thread.start()

    def put(self, message: Message, on_sent: Callable[[float], None] | None = None) -> None:
        """Queue ``message``; ``on_sent(t)`` is called from the worker thread with the
        ``time.perf_counter()`` at which every publisher had it (not when it is dropped)."""
        while True:
            try:
                self._q.put_nowait((time.perf_counter(), message, on_sent))
                break
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._q.get_nowait()
                    self._q.task_done()
                    self.stats.dropped += 1
        self.stats.depth_max = max(self.stats.depth_max, self._q.qsize())

    @property
    def depth(self) -> int:
        return self._q.qsize()

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                self._q.task_done()
                return
            t_put, msg, on_sent = item
            for pub in self.publishers:
                try:
                    pub.publish(msg)
                except Exception as exc:  # a broken publisher must not stop the others
                    name = type(pub).__name__
                    self.stats.errors += 1
                    self.stats.per_publisher_errors[name] = (
                        self.stats.per_publisher_errors.get(name, 0) + 1
                    )
                    log.warning("%s failed to publish: %s", name, exc)
            self.stats.published += 1
            t_done = time.perf_counter()
            self.stats.delays_ms.append((t_done - t_put) * 1e3)
            if on_sent is not None:
                try:
                    on_sent(t_done)
                except Exception as exc:  # a bookkeeping callback must not stop publishing
                    log.warning("publish callback failed: %s", exc)
            self._q.task_done()

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every queued message was handed to the publishers (True) or
        ``timeout`` passes (False)."""
        end = time.monotonic() + timeout
        while self._q.unfinished_tasks and time.monotonic() < end:
            time.sleep(0.002)
        return self._q.unfinished_tasks == 0

    def close(self, timeout: float = 5.0) -> None:
        self.flush(timeout)
        with contextlib.suppress(queue.Full):
            self._q.put(None, timeout=timeout)
        self._thread.join(timeout)
        for pub in self.publishers:
            pub.close()
