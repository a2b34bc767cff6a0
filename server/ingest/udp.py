"""UDP receiver: one thread, a large socket buffer, chunk reassembly, the shared pipeline."""

from __future__ import annotations

import logging
import os
import socket
import threading
from dataclasses import dataclass

from rsu.messages import MessageError, Reassembler
from server.ingest.pipeline import Outcome, Pipeline

log = logging.getLogger(__name__)

#: Linux SO_RCVBUFFORCE (needs CAP_NET_ADMIN; lifts the net.core.rmem_max cap). Not in
#: Python's socket module.
_SO_RCVBUFFORCE = 33
_MAX_DATAGRAM = 65535


@dataclass
class UdpStats:
    datagrams: int = 0
    bytes: int = 0
    errors: int = 0


def process_datagram(
    reassembler: Reassembler, pipeline: Pipeline, data: bytes, source: object
) -> Outcome | None:
    """One datagram through reassembly and the pipeline; None while a message is partial.

    Never raises on bad input: a bad chunk is counted as a rejection.
    """
    try:
        payload = reassembler.feed(data, source)
    except MessageError as exc:
        return pipeline.reject(exc.reason, str(exc))
    if payload is None:
        return None
    return pipeline.handle_payload(payload, "udp")


class UdpReceiver:
    """Receives datagrams on ``(host, port)`` in a background thread.

    ``port=0`` binds any free port; :attr:`port` tells which. Whole messages and chunks
    (:data:`rsu.messages.CHUNK_MAGIC`) are both accepted; the reassembler keys chunks by
    sender address, so two RSUs never mix.
    """

    def __init__(
        self,
        pipeline: Pipeline,
        host: str = "0.0.0.0",
        port: int = 5005,
        *,
        rcvbuf_bytes: int = 32 * 1024 * 1024,
        reassembly_timeout_s: float = 5.0,
        max_pending: int = 4096,
    ) -> None:
        self.pipeline = pipeline
        self.reassembler = Reassembler(
            timeout_s=reassembly_timeout_s,
            max_pending=max_pending,
            max_message_bytes=pipeline.max_message_bytes,
        )
        self.stats = UdpStats()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.rcvbuf_bytes = self._set_rcvbuf(rcvbuf_bytes)
        self.sock.bind((host, port))
        self.sock.settimeout(0.2)  # lets stop() take effect promptly
        self.host, self.port = self.sock.getsockname()[:2]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _set_rcvbuf(self, size: int) -> int:
        for opt in (_SO_RCVBUFFORCE, socket.SO_RCVBUF):
            try:
                self.sock.setsockopt(socket.SOL_SOCKET, opt, size)
                break
            except OSError:
                continue
        got = self.sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if got < size:
            log.warning(
                "UDP receive buffer is %d bytes (asked %d): raise net.core.rmem_max", got, size
            )
        return got

    def start(self) -> UdpReceiver:
        self._thread = threading.Thread(target=self._run, name="udp-ingest", daemon=True)
        self._thread.start()
        log.info("UDP ingest on %s:%d (rcvbuf %d bytes)", self.host, self.port, self.rcvbuf_bytes)
        return self

    def _run(self) -> None:
        recv = self.sock.recvfrom
        reassembler, pipeline = self.reassembler, self.pipeline
        stats = self.stats
        while not self._stop.is_set():
            try:
                data, addr = recv(_MAX_DATAGRAM)
            except TimeoutError:
                self.reassembler.expire()
                continue
            except OSError as exc:
                if self._stop.is_set():
                    break
                stats.errors += 1
                log.error("UDP receive failed: %s", exc)
                continue
            stats.datagrams += 1
            stats.bytes += len(data)
            process_datagram(reassembler, pipeline, data, addr)

    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped on this socket because its receive buffer was full
        (Linux ``/proc/net/udp`` "drops" column); None where that cannot be read. This is
        where an overloaded receiver sheds load, so it is exported as a counter."""
        try:
            inode = str(os.fstat(self.sock.fileno()).st_ino)
            with open("/proc/net/udp", encoding="ascii") as fh:
                next(fh)
                for line in fh:
                    cells = line.split()
                    if len(cells) >= 13 and cells[9] == inode:
                        return int(cells[-1])
        except (OSError, ValueError, StopIteration):
            return None
        return None

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self.sock.close()
