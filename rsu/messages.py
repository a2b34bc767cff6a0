"""The shared message schema (DESIGN.md "Messages (contract)") and its wire helpers.

Both the edge service and the back-office server import this module, so it depends only on
pydantic, cbor2 and the standard library (no server code, no vision runtime).

What is here:

* pydantic v2 models of the four contract messages (``objects``, ``warnings``,
  ``calibration``, ``status``) plus an ``image`` message (a JPEG snapshot, an extension of
  the contract used to carry images over chunked UDP), and :func:`parse_message` /
  :func:`validate_message` that pick the model from the ``type`` field;
* :func:`encode` / :func:`decode`: one message per datagram or Zenoh sample, as JSON (the
  contract) or CBOR (same fields);
* :func:`split_datagram` / :class:`Reassembler`: payloads larger than the path MTU are
  sent as numbered chunks and put back together, in any order, on the receiving side;
* :func:`sign` / :func:`verify`: an HMAC-SHA256 envelope around an encoded payload, and
  :class:`SequenceTracker`: per-stream sequence accounting (gaps, duplicates, restarts)
  that also serves as the anti-replay window when tags are verified;
* :class:`Sequencer`: the sender's side of ``seq``; :func:`to_datagrams` does encode, sign
  and split in one call.

Sequence numbers: ``seq`` counts the messages of one *stream*, a ``(rsu_id, type)`` pair —
an RSU numbers its objects, warnings, calibration, status and image messages
independently, each from 0 upwards by one.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import math
import struct
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import cbor2
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    TypeAdapter,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from rsu.errors import InputError

__all__ = [
    "CHUNK_MAGIC",
    "MESSAGE_TYPES",
    "RSU_ID_PATTERN",
    "SIGNED_MAGIC",
    "AuthError",
    "CalibrationMessage",
    "ImageMessage",
    "Message",
    "MessageError",
    "ObjectRecord",
    "ObjectsMessage",
    "Reassembler",
    "SequenceTracker",
    "Sequencer",
    "StatusMessage",
    "WarningRecord",
    "WarningsMessage",
    "decode",
    "decode_payload",
    "encode",
    "message_from_obj",
    "sign",
    "split_datagram",
    "to_datagrams",
    "validate_message",
    "verify",
    "zenoh_key",
]

#: The rsu_id rule of the contract: also makes ids safe as directory names.
RSU_ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
#: Object/vehicle class names: short lowercase identifiers ("car", "pedestrian", ...).
CLASS_PATTERN = r"^[a-z][a-z0-9_]{0,31}$"
MESSAGE_TYPES: tuple[str, ...] = ("objects", "warnings", "calibration", "status", "image")

#: Earliest plausible ``ts`` (2000-01-01T00:00:00Z) and latest representable one (year 3000):
#: a ts outside is a unit error (ms instead of s) or garbage, not a real frame time.
TS_MIN = 946_684_800.0
TS_MAX = 32_503_680_000.0
MAX_OBJECTS = 4096
MAX_WARNINGS = 1024
MAX_IMAGE_BYTES = 8 * 1024 * 1024
_URLSAFE = str.maketrans("-_", "+/")


class MessageError(InputError):
    """A payload that is not a valid message; ``reason`` is a short counter label."""

    def __init__(self, message: str, reason: str = "invalid") -> None:
        super().__init__(message)
        self.reason = reason


class AuthError(MessageError):
    """An HMAC envelope that is missing, malformed or carries a wrong tag."""


# --------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------

# allow_inf_nan=False makes NaN/inf a validation error everywhere (JSON has no NaN, but
# Python's json and CBOR both carry them).
# strict=True: a number sent as a string, a bool as a seq or 2.0 as an id is a sender bug.
_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True, strict=True)
_EXTENSIBLE = ConfigDict(extra="allow", allow_inf_nan=False, frozen=True, strict=True)

Finite = Annotated[float, Field(allow_inf_nan=False)]
Ts = Annotated[float, Field(ge=TS_MIN, le=TS_MAX, description="UTC epoch seconds")]
Seq = Annotated[int, Field(ge=0, lt=2**63)]
ObjectId = Annotated[int, Field(ge=0, lt=2**63)]
RsuId = Annotated[str, Field(pattern=RSU_ID_PATTERN)]


class _Header(BaseModel):
    """Fields every message carries: ``type``, ``rsu_id``, ``seq``, ``ts``."""

    model_config = _STRICT

    rsu_id: RsuId = Field(description="RSU identifier, [A-Za-z0-9_-]{1,64}")
    seq: Seq = Field(description="sequence number within the (rsu_id, type) stream")
    ts: Ts = Field(description="UTC epoch seconds of the frame")


def _without_none(doc: dict[str, Any], keys: tuple[str, ...]) -> dict[str, Any]:
    """Drop optional *extension* fields left unset, so that the wire format is exactly the
    contract's unless an extension is used (contract fields always appear, null or not)."""
    for k in keys:
        if doc.get(k, 0) is None:
            del doc[k]
    return doc


class ObjectRecord(BaseModel):
    """One tracked road user in the RSU's ground frame (J3224-aligned meaning).

    ``x_m, y_m``: metres in the RSU's scene frame; ``heading_deg`` clockwise from north;
    ``speed_mps`` over ground; ``pos_std_m`` 1-sigma position uncertainty. Fields the edge
    cannot fill yet (no calibration, no geo-reference, no heading at the first sighting)
    are ``null``. ``box_px`` (optional extension) is the image box in pixels.
    """

    model_config = ConfigDict(
        extra="forbid", allow_inf_nan=False, frozen=True, strict=True, populate_by_name=True
    )

    id: ObjectId
    cls: str = Field(alias="class", pattern=CLASS_PATTERN)
    conf: float = Field(ge=0.0, le=1.0)
    # null until the camera is calibrated (image-only tracking)
    x_m: float | None = Field(default=None, ge=-1e5, le=1e5)
    y_m: float | None = Field(default=None, ge=-1e5, le=1e5)
    lat: float | None = Field(default=None, ge=-90.0, le=90.0)
    lon: float | None = Field(default=None, ge=-180.0, le=180.0)
    heading_deg: float | None = Field(default=None, ge=0.0, le=360.0)
    speed_mps: float | None = Field(default=None, ge=0.0, le=200.0)
    accel_mps2: float | None = Field(default=None, ge=-100.0, le=100.0)
    length_m: float | None = Field(default=None, ge=0.0, le=50.0)
    width_m: float | None = Field(default=None, ge=0.0, le=20.0)
    height_m: float | None = Field(default=None, ge=0.0, le=20.0)
    pos_std_m: float | None = Field(default=None, ge=0.0, le=1e4)
    # Optional extension: the detection box in image pixels, (x1, y1, x2, y2).
    box_px: list[Finite] | None = Field(default=None, min_length=4, max_length=4)

    @model_serializer(mode="wrap")
    def _drop_unset_extensions(self, handler: Any) -> dict[str, Any]:
        return _without_none(handler(self), ("box_px",))


class ObjectsMessage(_Header):
    """``type: objects`` — every tracked object of one frame."""

    type: Literal["objects"] = "objects"
    frame: int = Field(ge=0, lt=2**63)
    calib_version: int | None = Field(default=None, ge=0, lt=2**63)
    # Optional extension: whether ground positions come from a calibrated camera.
    calibrated: bool | None = None
    objects: list[ObjectRecord] = Field(max_length=MAX_OBJECTS)

    @model_serializer(mode="wrap")
    def _drop_unset_extensions(self, handler: Any) -> dict[str, Any]:
        return _without_none(handler(self), ("calibrated",))


WarningKind = Literal["ttc", "pet", "pedestrian", "speeding", "wrong_way", "stopped"]
Severity = Literal["info", "warning", "critical"]


class WarningRecord(BaseModel):
    """One safety warning; ``objects`` are the ids (of the objects message) involved."""

    model_config = _STRICT

    kind: WarningKind
    severity: Severity
    objects: list[ObjectId] = Field(max_length=64)
    ttc_s: float | None = Field(default=None, ge=0.0, le=1e4)
    pet_s: float | None = Field(default=None, ge=0.0, le=1e4)
    lat: float | None = Field(default=None, ge=-90.0, le=90.0)
    lon: float | None = Field(default=None, ge=-180.0, le=180.0)
    valid_until: float | None = Field(default=None, ge=TS_MIN, le=TS_MAX)


class WarningsMessage(_Header):
    """``type: warnings`` — the warnings raised at one frame."""

    type: Literal["warnings"] = "warnings"
    warnings: list[WarningRecord] = Field(max_length=MAX_WARNINGS)


def _all_finite(value: object, depth: int = 0) -> bool:
    if depth > 64:
        return False
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_all_finite(v, depth + 1) for v in value.values())
    if isinstance(value, list | tuple):
        return all(_all_finite(v, depth + 1) for v in value)
    return True


class _Extensible(_Header):
    """A header message that keeps unknown fields; they must still be JSON-safe."""

    model_config = _EXTENSIBLE

    @model_validator(mode="after")
    def _extras_finite(self) -> _Extensible:
        # Free-form parts would otherwise keep NaN/inf and break JSON output downstream.
        if not _all_finite(self.model_extra or {}) or not _all_finite(
            {k: getattr(self, k) for k in type(self).model_fields}
        ):
            raise ValueError("free-form fields must hold finite numbers (no NaN/inf)")
        return self


class CalibrationMessage(_Extensible):
    """``type: calibration`` — the ``rsu calibrate vehicles`` output plus ``calib_version``.

    Extends with optional fields (extra keys are kept), because the calibrate output itself
    may grow; the core camera fields are validated.
    """

    type: Literal["calibration"] = "calibration"
    calib_version: int = Field(ge=0, lt=2**63)
    f_px: float = Field(gt=0.0, le=1e6)
    camera_height_m: float | None = Field(default=None, gt=0.0, le=1e3)
    tilt_deg: float | None = Field(default=None, ge=-90.0, le=90.0)
    roll_deg: float | None = Field(default=None, ge=-180.0, le=180.0)
    R: list[list[Finite]] | None = Field(default=None, min_length=3, max_length=3)
    T: list[Finite] | None = Field(default=None, min_length=3, max_length=3)
    n_vehicles: int | None = Field(default=None, ge=0)
    n_observations: int | None = Field(default=None, ge=0)
    reprojection_rmse_px: float | None = Field(default=None, ge=0.0)
    uncertainty: dict[str, Any] | None = None
    history: list[dict[str, Any]] | None = Field(default=None, max_length=100_000)

    @field_validator("R")
    @classmethod
    def _r_is_3x3(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is not None and any(len(row) != 3 for row in value):
            raise ValueError("R must be a 3x3 matrix")
        return value


class StatusMessage(_Extensible):
    """``type: status`` — health of the edge; free-form beyond the header (extra kept)."""

    type: Literal["status"] = "status"


class ImageMessage(_Header):
    """``type: image`` — one JPEG snapshot (extension: images over chunked UDP).

    In JSON ``jpeg`` is base64 text (URL-safe or standard alphabet); in CBOR it is a byte
    string.
    """

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        frozen=True,
        strict=True,
        ser_json_bytes="base64",
    )

    type: Literal["image"] = "image"
    jpeg: bytes = Field(min_length=4, max_length=MAX_IMAGE_BYTES)

    @field_validator("jpeg", mode="before")
    @classmethod
    def _from_base64(cls, value: Any) -> Any:
        if isinstance(value, str):
            if len(value) > MAX_IMAGE_BYTES * 4 // 3 + 4:
                raise ValueError("jpeg too long")
            try:
                # pydantic writes the URL-safe alphabet; accept the standard one too.
                return base64.b64decode(value.translate(_URLSAFE), validate=True)
            except (ValueError, binascii.Error) as exc:
                raise ValueError(f"jpeg is not valid base64: {exc}") from None
        return value

    @field_validator("jpeg")
    @classmethod
    def _is_jpeg(cls, value: bytes) -> bytes:
        if not value.startswith(b"\xff\xd8"):
            raise ValueError("jpeg does not start with the JPEG SOI marker FF D8")
        return value


Message = Annotated[
    ObjectsMessage | WarningsMessage | CalibrationMessage | StatusMessage | ImageMessage,
    Field(discriminator="type"),
]
_MESSAGE_ADAPTER: TypeAdapter[Any] = TypeAdapter(Message)


def _reason_of(exc: ValidationError) -> str:
    """A short counter label for the first validation error (``type``, ``range``, ...)."""
    errors = exc.errors(include_url=False)
    if not errors:
        return "invalid"
    first = errors[0]
    loc = tuple(first.get("loc", ()))
    if loc and loc[0] in MESSAGE_TYPES:  # the discriminated union puts the tag first
        loc = loc[1:]
    kind = str(first.get("type", "invalid"))
    if kind == "missing":
        return "missing_field"
    if loc and loc[0] == "rsu_id":
        return "bad_rsu_id"
    if kind == "json_invalid":
        return "bad_json"
    if kind in ("union_tag_invalid", "union_tag_not_found"):
        return "bad_type"
    if kind == "finite_number":
        return "non_finite"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        return "out_of_range"
    if kind == "extra_forbidden":
        return "unknown_field"
    if kind in ("too_long", "too_short"):
        return "bad_length"
    return "bad_value"


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors(include_url=False)[:3]:
        loc = ".".join(str(p) for p in err.get("loc", ())) or "<message>"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


def message_from_obj(obj: object) -> Message:
    """Validate an already-parsed mapping (``dict``) into its message model.

    Raises :class:`MessageError` with a ``reason`` label and a text naming the field.
    """
    if not isinstance(obj, Mapping):
        raise MessageError(
            f"message must be a JSON/CBOR object, got {type(obj).__name__}", "not_object"
        )
    try:
        return _MESSAGE_ADAPTER.validate_python(obj)
    except ValidationError as exc:
        raise MessageError(f"invalid message: {_describe(exc)}", _reason_of(exc)) from None


#: Alias kept for readability at call sites that already hold a dict.
validate_message = message_from_obj


def zenoh_key(message: Message) -> str:
    """Zenoh key of ``message``: ``rsu/<rsu_id>/<type>`` (contract)."""
    return f"rsu/{message.rsu_id}/{message.type}"


# --------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------

Format = Literal["json", "cbor"]


def _to_obj(message: Message) -> dict[str, Any]:
    # by_alias: ObjectRecord.cls travels as "class" (the contract name).
    return message.model_dump(mode="python", by_alias=True)


def encode(message: Message, fmt: Format = "json") -> bytes:
    """Encode one message: compact UTF-8 JSON (contract) or CBOR with the same fields."""
    if fmt == "json":
        return message.model_dump_json(by_alias=True).encode()
    if fmt == "cbor":
        return cbor2.dumps(_to_obj(message))
    raise InputError(f"unknown message format {fmt!r}; valid: json, cbor")


def _parse_json(payload: bytes) -> object:
    try:
        return json.loads(payload, parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError, RecursionError) as exc:
        raise MessageError(f"not valid JSON: {exc}", "bad_json") from None


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed in a message")


def decode_payload(payload: bytes) -> object:
    """Parse a JSON or CBOR payload (autodetected) into Python objects, unvalidated.

    JSON objects start with ``{`` (after optional whitespace); anything else is read as
    CBOR, whose maps start with a byte in 0xA0–0xBF.
    """
    head = payload.lstrip(b" \t\r\n")[:1]
    if head == b"{":
        return _parse_json(payload)
    if not head:
        raise MessageError("empty payload", "empty")
    if not 0xA0 <= head[0] <= 0xBF:
        raise MessageError(
            f"payload is neither a JSON object nor a CBOR map (first byte 0x{head[0]:02x})",
            "bad_encoding",
        )
    try:
        obj = cbor2.loads(payload)
    except (cbor2.CBORDecodeError, ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise MessageError(f"not valid CBOR: {exc}", "bad_cbor") from None
    return _check_cbor_floats(obj)


def _check_cbor_floats(obj: object, depth: int = 0) -> object:
    # CBOR can carry NaN/inf; pydantic rejects them in float fields, but free-form parts
    # (status extras, calibration.uncertainty) would keep them and break JSON output later.
    if depth > 64:
        raise MessageError("CBOR payload nested deeper than 64 levels", "bad_cbor")
    if isinstance(obj, float) and not math.isfinite(obj):
        raise MessageError("non-finite number in CBOR payload", "non_finite")
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                raise MessageError("CBOR map keys must be text strings", "bad_cbor")
            _check_cbor_floats(v, depth + 1)
    elif isinstance(obj, list):
        for v in obj:
            _check_cbor_floats(v, depth + 1)
    elif not isinstance(obj, str | int | float | bool | bytes | type(None)):
        raise MessageError(f"unsupported CBOR item {type(obj).__name__}", "bad_cbor")
    return obj


def decode(payload: bytes) -> Message:
    """Decode and validate one JSON or CBOR message (autodetected)."""
    if payload.lstrip(b" \t\r\n")[:1] == b"{":
        # pydantic-core's own JSON parser: about twice as fast as json.loads + validation,
        # and it rejects NaN/Infinity literals.
        try:
            return _MESSAGE_ADAPTER.validate_json(payload)
        except ValidationError as exc:
            raise MessageError(f"invalid message: {_describe(exc)}", _reason_of(exc)) from None
    return message_from_obj(decode_payload(payload))


# --------------------------------------------------------------------------------------
# Chunking
# --------------------------------------------------------------------------------------

#: Chunk datagram: magic, version, message id (u32), index (u16), count (u16), payload.
CHUNK_MAGIC = b"RSUC"
_CHUNK_VERSION = 1
_CHUNK_HEADER = struct.Struct("!4sBIHH")
CHUNK_HEADER_SIZE = _CHUNK_HEADER.size  # 13 bytes
MAX_CHUNKS = 65535


def split_datagram(payload: bytes, mtu: int, message_id: int) -> list[bytes]:
    """Split ``payload`` into datagrams of at most ``mtu`` bytes.

    A payload that fits is returned unchanged as the only datagram (receivers tell chunks
    from whole messages by :data:`CHUNK_MAGIC`, which no JSON object or CBOR map starts
    with). Otherwise each chunk carries a 13-byte header: magic, version, ``message_id``
    (u32, unique per sender among messages in flight), its index and the chunk count.
    """
    if mtu <= CHUNK_HEADER_SIZE + 1:
        raise InputError(f"mtu {mtu} too small: must exceed {CHUNK_HEADER_SIZE + 1} bytes")
    if len(payload) <= mtu:
        return [payload]
    body = mtu - CHUNK_HEADER_SIZE
    count = -(-len(payload) // body)
    if count > MAX_CHUNKS:
        raise InputError(f"payload of {len(payload)} bytes needs {count} chunks (> {MAX_CHUNKS})")
    mid = message_id & 0xFFFFFFFF
    return [
        _CHUNK_HEADER.pack(CHUNK_MAGIC, _CHUNK_VERSION, mid, i, count)
        + payload[i * body : (i + 1) * body]
        for i in range(count)
    ]


@dataclass
class _Pending:
    count: int
    parts: dict[int, bytes]
    size: int
    first_seen: float


@dataclass
class ReassemblyStats:
    """Counters of a :class:`Reassembler` (all monotonic)."""

    chunks: int = 0
    completed: int = 0
    expired: int = 0  # incomplete messages dropped after the timeout (a chunk was lost)
    duplicate_chunks: int = 0
    bad_chunks: int = 0
    evicted: int = 0  # dropped because too many messages were in flight
    oversized: int = 0


@dataclass
class Reassembler:
    """Puts chunked datagrams back together, tolerating reordering and loss.

    ``feed(datagram, source)`` returns the whole payload once every chunk of a message has
    arrived (in any order), or ``None``. Incomplete messages are dropped after
    ``timeout_s`` (counted as ``expired``: a chunk was lost), the oldest one first when
    more than ``max_pending`` messages or ``max_total_bytes`` are held (so a flood of
    never-completed chunks cannot exhaust memory). ``clock`` is injectable for tests.
    """

    timeout_s: float = 5.0
    max_pending: int = 1024
    max_message_bytes: int = 16 * 1024 * 1024
    max_total_bytes: int = 256 * 1024 * 1024
    clock: Any = time.monotonic
    stats: ReassemblyStats = field(default_factory=ReassemblyStats)
    _pending: dict[tuple[object, int], _Pending] = field(default_factory=dict, repr=False)
    _last_sweep: float = field(default=0.0, repr=False)
    _total: int = field(default=0, repr=False)

    @staticmethod
    def is_chunk(datagram: bytes) -> bool:
        return datagram[:4] == CHUNK_MAGIC

    def feed(self, datagram: bytes, source: object = None) -> bytes | None:
        """Accept one datagram; whole (unchunked) payloads pass straight through."""
        if not self.is_chunk(datagram):
            return datagram
        self.stats.chunks += 1
        now = self.clock()
        if now - self._last_sweep >= min(1.0, self.timeout_s):
            self.expire(now)
        if len(datagram) < CHUNK_HEADER_SIZE:
            self.stats.bad_chunks += 1
            raise MessageError("chunk shorter than its header", "bad_chunk")
        _, version, mid, index, count = _CHUNK_HEADER.unpack_from(datagram)
        if version != _CHUNK_VERSION or count == 0 or index >= count:
            self.stats.bad_chunks += 1
            raise MessageError(
                f"bad chunk header (version {version}, index {index}, count {count})",
                "bad_chunk",
            )
        key = (source, mid)
        entry = self._pending.get(key)
        if entry is None:
            if len(self._pending) >= self.max_pending:
                self._evict_oldest()
            entry = _Pending(count=count, parts={}, size=0, first_seen=now)
            self._pending[key] = entry
        elif entry.count != count:
            self.stats.bad_chunks += 1
            raise MessageError("chunk count differs from earlier chunks", "bad_chunk")
        if index in entry.parts:
            self.stats.duplicate_chunks += 1
            return None
        body = datagram[CHUNK_HEADER_SIZE:]
        if entry.size + len(body) > self.max_message_bytes:
            self._drop(key)
            self.stats.oversized += 1
            raise MessageError(
                f"chunked message exceeds {self.max_message_bytes} bytes", "oversized"
            )
        entry.size += len(body)
        self._total += len(body)
        entry.parts[index] = body
        if len(entry.parts) < entry.count:
            while self._total > self.max_total_bytes and len(self._pending) > 1:
                self._evict_oldest()
            return None
        self._drop(key)
        self.stats.completed += 1
        return b"".join(entry.parts[i] for i in range(entry.count))

    def _drop(self, key: tuple[object, int]) -> None:
        entry = self._pending.pop(key)
        self._total -= entry.size

    def _evict_oldest(self) -> None:
        # dicts keep insertion order, which is first-seen order
        self._drop(next(iter(self._pending)))
        self.stats.evicted += 1

    def expire(self, now: float | None = None) -> int:
        """Drop messages older than ``timeout_s``; returns how many were dropped."""
        now = self.clock() if now is None else now
        self._last_sweep = now
        stale = [k for k, p in self._pending.items() if now - p.first_seen > self.timeout_s]
        for k in stale:
            self._drop(k)
        self.stats.expired += len(stale)
        return len(stale)

    @property
    def pending(self) -> int:
        return len(self._pending)


# --------------------------------------------------------------------------------------
# Authentication and sequence tracking
# --------------------------------------------------------------------------------------

#: Signed envelope: magic, key-id length (u8), key id (ASCII), 32-byte tag, payload.
SIGNED_MAGIC = b"RSUH"
_TAG_SIZE = 32


def _tag(key: bytes, key_id: bytes, payload: bytes) -> bytes:
    return hmac.new(key, SIGNED_MAGIC + key_id + payload, hashlib.sha256).digest()


def sign(payload: bytes, key: bytes, key_id: str) -> bytes:
    """Wrap an encoded message in an HMAC-SHA256 envelope.

    ``key_id`` is normally the rsu_id (the server holds one key per RSU and checks that the
    message's rsu_id matches it, so one RSU's key cannot speak for another). The tag covers
    the key id and the payload, hence ``seq`` and ``ts`` too; chunk the envelope, not the
    payload, when it exceeds the MTU.
    """
    kid = key_id.encode("ascii")
    if not 1 <= len(kid) <= 255:
        raise InputError(f"key_id must be 1..255 ASCII characters, got {len(kid)}")
    return SIGNED_MAGIC + bytes([len(kid)]) + kid + _tag(key, kid, payload) + payload


def to_datagrams(
    message: Message,
    *,
    fmt: Format = "json",
    mtu: int = 1400,
    message_id: int = 0,
    key: bytes | None = None,
    key_id: str | None = None,
) -> list[bytes]:
    """Everything a sender does to put ``message`` on UDP: encode, sign, split.

    ``key`` signs with HMAC-SHA256 (``key_id`` defaults to the rsu_id); ``message_id``
    must differ between messages in flight from one socket (a counter modulo 2^32 will do).
    """
    payload = encode(message, fmt)
    if key is not None:
        payload = sign(payload, key, key_id or message.rsu_id)
    return split_datagram(payload, mtu, message_id)


def is_signed(datagram: bytes) -> bool:
    return datagram[:4] == SIGNED_MAGIC


def unwrap(envelope: bytes) -> tuple[str, bytes, bytes]:
    """Split a signed envelope into ``(key_id, tag, payload)`` without checking the tag."""
    if not is_signed(envelope) or len(envelope) < 5:
        raise AuthError("message is not signed (no HMAC envelope)", "unsigned")
    n = envelope[4]
    end = 5 + n + _TAG_SIZE
    if n == 0 or len(envelope) < end:
        raise AuthError("truncated HMAC envelope", "bad_envelope")
    try:
        key_id = envelope[5 : 5 + n].decode("ascii")
    except UnicodeDecodeError:
        raise AuthError("HMAC key id is not ASCII", "bad_envelope") from None
    return key_id, envelope[5 + n : end], envelope[end:]


def verify(envelope: bytes, keys: Mapping[str, bytes]) -> tuple[str, bytes]:
    """Check the HMAC tag of ``envelope`` against ``keys`` (key id → secret).

    Returns ``(key_id, payload)``; raises :class:`AuthError` (reason ``unsigned``,
    ``bad_envelope``, ``unknown_key`` or ``bad_tag``) otherwise. Constant-time compare.
    """
    key_id, tag, payload = unwrap(envelope)
    key = keys.get(key_id)
    if key is None:
        raise AuthError(f"no key configured for key id {key_id!r}", "unknown_key")
    if not hmac.compare_digest(tag, _tag(key, key_id.encode("ascii"), payload)):
        raise AuthError(f"HMAC tag mismatch for key id {key_id!r}", "bad_tag")
    return key_id, payload


Verdict = Literal["new", "out_of_order", "duplicate", "restart", "stale"]


@dataclass
class StreamStats:
    """Per-stream counters of a :class:`SequenceTracker`."""

    received: int = 0
    gaps: int = 0  # sequence numbers skipped and not (yet) filled
    duplicates: int = 0
    out_of_order: int = 0
    restarts: int = 0
    stale: int = 0
    highest: int = -1
    max_ts: float = -math.inf


class _Stream:
    __slots__ = ("ring_seq", "ring_ts", "stats")

    def __init__(self, window: int) -> None:
        self.ring_seq = [-1] * window
        self.ring_ts = [0.0] * window
        self.stats = StreamStats()


class SequenceTracker:
    """Sequence accounting per stream (normally ``(rsu_id, type)``).

    ``observe(stream, seq, ts)`` classifies a message:

    * ``duplicate`` — this exact ``(seq, ts)`` was already seen within the last ``window``
      sequence numbers (store-and-forward resends, replays): drop it;
    * ``new`` — beyond the highest seq so far (skipped numbers are counted as gaps);
    * ``out_of_order`` — within the window and not seen before (fills a gap);
    * ``restart`` — older than the window but with a ts newer than anything seen: the
      sender restarted its counter; the stream is reset;
    * ``stale`` — older than the window with an old ts: cannot be told from a replay.

    Used as the anti-replay window when HMAC tags are verified: accept only ``new``,
    ``out_of_order`` and ``restart``. A replayed message repeats its original ``(seq,
    ts)``, so it is either still in the window (duplicate) or older than it with a ts no
    newer than the newest seen (stale). The ts-versus-wall-clock window is the caller's.
    """

    def __init__(self, window: int = 4096) -> None:
        if window < 1:
            raise InputError(f"window must be >= 1, got {window}")
        self.window = window
        self._streams: dict[object, _Stream] = {}

    def observe(self, stream: object, seq: int, ts: float) -> Verdict:
        st = self._streams.get(stream)
        if st is None:
            st = self._streams[stream] = _Stream(self.window)
        s = st.stats
        i = seq % self.window
        if s.highest < 0:
            verdict: Verdict = "new"
        elif st.ring_seq[i] == seq and st.ring_ts[i] == ts:
            s.duplicates += 1
            return "duplicate"
        elif seq > s.highest:
            s.gaps += seq - s.highest - 1
            verdict = "new"
        elif seq > s.highest - self.window:
            if st.ring_seq[i] == seq and ts > s.max_ts:
                # Same number, newer frame: the counter restarted inside the window.
                self._reset(st, "restart")
                verdict = "restart"
            else:
                s.out_of_order += 1
                s.gaps = max(0, s.gaps - 1)
                verdict = "out_of_order"
        elif ts > s.max_ts:
            self._reset(st, "restart")
            verdict = "restart"
        else:
            s.stale += 1
            return "stale"
        if verdict == "restart":
            s.highest = seq
        st.ring_seq[i] = seq
        st.ring_ts[i] = ts
        s.received += 1
        if seq > s.highest:
            s.highest = seq
        if ts > s.max_ts:
            s.max_ts = ts
        return verdict

    def forget(self, stream: object, seq: int, ts: float) -> None:
        """Undo the record of ``(seq, ts)`` (the message could not be stored), so that a
        resend of it is accepted (as ``out_of_order``) instead of dropped as a duplicate."""
        st = self._streams.get(stream)
        if st is None:
            return
        i = seq % self.window
        if st.ring_seq[i] == seq and st.ring_ts[i] == ts:
            st.ring_seq[i] = -1
            st.stats.received -= 1

    def _reset(self, st: _Stream, _why: str) -> None:
        st.ring_seq = [-1] * self.window
        st.ring_ts = [0.0] * self.window
        st.stats.restarts += 1
        st.stats.highest = -1

    def stats(self, stream: object) -> StreamStats | None:
        st = self._streams.get(stream)
        return None if st is None else st.stats

    def streams(self) -> Iterator[tuple[object, StreamStats]]:
        for key, st in list(self._streams.items()):
            yield key, st.stats


class Sequencer:
    """The sender's ``seq``: one counter per message type, each from 0 upwards by one."""

    def __init__(self) -> None:
        self._next: dict[str, int] = {}

    def next(self, message_type: str) -> int:
        n = self._next.get(message_type, 0)
        self._next[message_type] = n + 1
        return n
