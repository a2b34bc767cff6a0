"""Configuration of the back office (``rsu-server --config FILE.yaml``).

Every section is a pydantic model with ``extra="forbid"``, bounds and a description on each
field, so a typo or an out-of-range value fails at start with the field's name. Only
:func:`load_config` touches the disk. With no file at all the defaults give a working
server (UDP 5005, HTTP 8080, archive ``./archive``, no Zenoh, no keys).

Example::

    archive:
      path: /var/lib/rsu-server/archive
      gzip_closed: true
      retention_days: 90
      max_disk_bytes: 200000000000
    udp: {port: 5005, rcvbuf_bytes: 67108864}
    http: {port: 8080}
    zenoh:
      enabled: true
      mode: peer
      listen: ["tcp/0.0.0.0:7447"]
    auth:
      hmac_keys: {rsu-001: "hex:6b6579"}
      write_tokens: ["change-me"]
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from rsu.errors import ConfigError
from rsu.messages import RSU_ID_PATTERN

_FORBID = ConfigDict(extra="forbid")


class UdpConfig(BaseModel):
    model_config = _FORBID

    enabled: bool = Field(True, description="run the UDP receiver")
    host: str = Field("0.0.0.0", description="address to bind the UDP receiver to")
    port: int = Field(5005, ge=0, le=65535, description="UDP port (0: any free port)")
    rcvbuf_bytes: int = Field(
        32 * 1024 * 1024,
        ge=65536,
        le=1024 * 1024 * 1024,
        description="requested SO_RCVBUF; a large buffer absorbs bursts without loss",
    )
    reassembly_timeout_s: float = Field(
        5.0, gt=0.0, le=600.0, description="drop a chunked message incomplete after this long"
    )
    max_pending_messages: int = Field(
        4096, ge=1, le=1_000_000, description="chunked messages in flight at once"
    )


class HttpConfig(BaseModel):
    model_config = _FORBID

    host: str = Field("0.0.0.0", description="address of the REST API and dashboard")
    port: int = Field(8080, ge=0, le=65535, description="HTTP port (0: any free port)")


class ZenohConfig(BaseModel):
    model_config = _FORBID

    enabled: bool = Field(False, description="subscribe to the RSUs over Zenoh")
    mode: Literal["peer", "client"] = Field("peer", description="Zenoh session mode")
    listen: list[str] = Field(
        default_factory=list, description="endpoints to listen on, e.g. tcp/0.0.0.0:7447"
    )
    connect: list[str] = Field(
        default_factory=list, description="endpoints to connect to (routers or peers)"
    )
    key_expr: str = Field("rsu/**", min_length=1, description="key expression to subscribe to")
    multicast_scouting: bool = Field(
        False, description="enable multicast scouting (off: only the listed endpoints)"
    )
    tls: dict[str, str | bool] | None = Field(
        None,
        description="Zenoh transport/link/tls settings for tls/ endpoints (e.g. "
        "root_ca_certificate, listen_private_key, listen_certificate, enable_mtls)",
    )


class AuthConfig(BaseModel):
    model_config = _FORBID

    hmac_keys: dict[str, str] = Field(
        default_factory=dict,
        description="HMAC-SHA256 secret per rsu_id (UTF-8 text, or hex prefixed with 'hex:')",
    )
    require_signed: bool | None = Field(
        None, description="reject unsigned messages (default: when any key is configured)"
    )
    replay_window_s: float = Field(
        300.0,
        gt=0.0,
        le=7 * 86400.0,
        description="signed messages with ts further than this from now are replays",
    )
    sequence_window: int = Field(
        4096, ge=16, le=1_000_000, description="recent sequence numbers remembered per stream"
    )
    write_tokens: list[str] = Field(
        default_factory=list,
        description="bearer tokens for HTTP ingest, image upload and retention",
    )
    read_tokens: list[str] = Field(
        default_factory=list, description="bearer tokens for reads; empty: reads are open"
    )

    @field_validator("hmac_keys")
    @classmethod
    def _key_names(cls, value: dict[str, str]) -> dict[str, str]:
        import re

        for rsu_id, secret in value.items():
            if not re.match(RSU_ID_PATTERN, rsu_id):
                raise ValueError(f"hmac_keys: {rsu_id!r} is not a valid rsu_id")
            if not secret:
                raise ValueError(f"hmac_keys: empty secret for {rsu_id!r}")
            if secret.startswith("hex:"):
                try:
                    bytes.fromhex(secret[4:])
                except ValueError:
                    raise ValueError(f"hmac_keys: secret of {rsu_id!r} is not valid hex") from None
        return value

    def keys_bytes(self) -> dict[str, bytes]:
        return {
            k: bytes.fromhex(v[4:]) if v.startswith("hex:") else v.encode()
            for k, v in self.hmac_keys.items()
        }

    @property
    def signed_required(self) -> bool:
        return bool(self.hmac_keys) if self.require_signed is None else self.require_signed


class LimitsConfig(BaseModel):
    model_config = _FORBID

    max_message_bytes: int = Field(
        16 * 1024 * 1024,
        ge=1024,
        le=256 * 1024 * 1024,
        description="largest accepted message (after reassembly), bytes",
    )
    max_future_s: float = Field(
        60.0, ge=0.0, le=86400.0, description="reject messages whose ts is this far ahead of now"
    )


class ArchiveConfig(BaseModel):
    model_config = _FORBID

    path: Path = Field(Path("archive"), description="archive root directory")
    flush_interval_s: float = Field(
        0.5, gt=0.0, le=60.0, description="buffered rows are written at least this often"
    )
    close_grace_s: float = Field(
        120.0,
        ge=0.0,
        le=86400.0,
        description="an hour file is closed (fsync, manifest) this long after its hour ends",
    )
    idle_close_s: float = Field(
        10.0, ge=0.0, le=86400.0, description="a past hour reopened by late data closes when idle"
    )
    gzip_closed: bool = Field(False, description="gzip hour files once closed")
    retention_days: float | None = Field(
        None, gt=0.0, le=36500.0, description="delete dates older than this (None: keep all)"
    )
    max_disk_bytes: int | None = Field(
        None, ge=1024 * 1024, description="delete the oldest dates beyond this total size"
    )
    live_window_s: float = Field(
        120.0, ge=1.0, le=3600.0, description="recent data kept in memory for the live views"
    )


class ServerConfig(BaseModel):
    """The whole back-office configuration (one YAML document)."""

    model_config = _FORBID

    archive: ArchiveConfig = Field(default_factory=ArchiveConfig)
    udp: UdpConfig = Field(default_factory=UdpConfig)
    http: HttpConfig = Field(default_factory=HttpConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    auth: AuthConfig = Field(default_factory=AuthConfig)
    limits: LimitsConfig = Field(default_factory=LimitsConfig)


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(p) for p in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg')}")
    return "; ".join(parts)


def config_from_dict(doc: object) -> ServerConfig:
    """Validate a parsed document; raises :class:`ConfigError` naming the bad field."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"server config must be a mapping, got {type(doc).__name__}")
    try:
        return ServerConfig.model_validate(doc)
    except ValidationError as exc:
        raise ConfigError(f"invalid server config: {_describe(exc)}") from None


def load_config(path: str | Path) -> ServerConfig:
    """Read and validate a YAML config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read server config {p}: {exc}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"server config {p} is not valid YAML: {exc}") from None
    return config_from_dict(doc)
