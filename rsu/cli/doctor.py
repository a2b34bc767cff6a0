"""``rsu doctor [--config FILE] [--json] [--timeout S]``: is this box ready to run ``rsu run``?

Checks, in order, and says what is wrong in words:

* ``config``   — the YAML file loads and validates (nothing else is checked when it fails);
* ``source``   — the camera or video file opens and delivers one frame within the timeout;
* ``detector`` — the configured detector builds (its ONNX model loads) and runs on a frame;
* ``keypoints``— the keypoint ONNX model loads (when keypoints are enabled);
* ``clock``    — the system clock is synchronised, asked of ``chronyc tracking`` or
  ``timedatectl``; when neither can tell, the answer is ``unknown`` (never a guess);
* ``disk``     — the edge storage folder is writable and has room for ``storage.max_mb``;
* ``security`` — the HMAC key file exists, is long enough and not readable by others;
* ``udp``      — every UDP target resolves;
* ``zenoh``    — every ``tcp/``, ``tls/`` or ``ws/`` connect endpoint accepts a TCP
  connection within the timeout (other protocols are listed as not checked);
* ``server``   — ``GET <backhaul.url>/api/v1/healthz`` answers ``status: ok``.

Each check ends ``ok``, ``warn``, ``fail``, ``unknown`` or ``skip``. The exit code is 1 when
any check failed and 0 otherwise (warnings and unknowns do not fail). An invalid config is
reported as a failed ``config`` check (exit 1), not as a usage error, so that ``--json``
always prints one document: ``{"ok": bool, "checks": [{"name", "status", "detail"}]}``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import socket
import stat
import subprocess
import threading
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rsu.config import RsuConfig, load_config
from rsu.errors import ConfigError, RsuError

log = logging.getLogger(__name__)

Status = Literal["ok", "warn", "fail", "unknown", "skip"]

#: Largest clock offset (s) still reported as fine: at 30 m/s a 0.1 s error is 3 m of
#: position disagreement between two units' messages.
MAX_CLOCK_OFFSET_S = 0.1
#: HMAC-SHA256 keys shorter than the hash output (32 bytes) are discouraged by RFC 2104.
MIN_KEY_BYTES = 32


@dataclass(frozen=True)
class Check:
    """One finding: ``name`` of the check, its ``status`` and a sentence in ``detail``."""

    name: str
    status: Status
    detail: str


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "doctor",
        help="check camera, models, clock, disk, Zenoh and server before `rsu run`",
        description=(
            "Check that the edge service can run here: the video source delivers a frame, "
            "the detector and keypoint models load, the clock is synchronised, the storage "
            "disk has room, the Zenoh endpoints and the back-office server are reachable. "
            "Exit code 1 when any check fails."
        ),
    )
    p.add_argument("--config", type=Path, help="the rsu.yaml to check (default: built-in)")
    p.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds allowed for the first frame and for each network check (default 5)",
    )
    p.set_defaults(func=cmd_doctor)


def cmd_doctor(args: argparse.Namespace) -> int:
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be positive, got {args.timeout}")
    checks = run_checks(args.config, timeout_s=args.timeout)
    failed = [c for c in checks if c.status == "fail"]
    if args.json:
        from rsu.cli.main import emit_json

        emit_json({"ok": not failed, "checks": [asdict(c) for c in checks]})
    else:
        width = max(len(c.name) for c in checks)
        for c in checks:
            print(f"{c.status.upper():<8}{c.name:<{width + 2}}{c.detail}")
        if failed:
            print(f"\n{len(failed)} problem(s) found:")
            for c in failed:
                print(f"  - {c.name}: {c.detail}")
        else:
            doubtful = [c.name for c in checks if c.status in ("warn", "unknown")]
            tail = f" (look at: {', '.join(doubtful)})" if doubtful else ""
            print(f"\nno failed checks{tail}")
    return 1 if failed else 0


def run_checks(config_path: str | Path | None, *, timeout_s: float = 5.0) -> list[Check]:
    """Every check against the config at ``config_path`` (None: the defaults)."""
    try:
        cfg = load_config(config_path)
    except ConfigError as exc:
        return [Check("config", "fail", str(exc))]
    where = str(config_path) if config_path is not None else "built-in defaults"
    checks = [Check("config", "ok", f"{where} is valid (rsu_id {cfg.rsu_id})")]
    source_check, frame = check_source(cfg, timeout_s)
    checks.append(source_check)
    checks.append(check_detector(cfg, frame))
    checks.append(check_keypoints(cfg))
    checks.append(check_clock())
    checks.append(check_disk(cfg))
    checks.append(check_security(cfg))
    checks.extend(check_udp(cfg))
    checks.extend(check_zenoh(cfg, timeout_s))
    checks.append(check_server(cfg, timeout_s))
    return checks


# ---------------------------------------------------------------------------------------
# source, detector, keypoints
# ---------------------------------------------------------------------------------------
def _redact(uri: str) -> str:
    """``rtsp://user:pass@host/...`` → ``rtsp://***@host/...`` (never print passwords)."""
    scheme, sep, rest = uri.partition("://")
    if sep and "@" in rest:
        return f"{scheme}://***@{rest.split('@', 1)[1]}"
    return uri


def _with_timeout(fn: Callable[[], Any], timeout_s: float) -> tuple[bool, Any]:
    """Run ``fn`` on a daemon thread: (finished, result or the exception it raised).

    A camera driver or an RTSP server can block a read for minutes; the thread is left
    behind (daemon) rather than hanging the doctor.
    """
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["result"] = fn()
        except Exception as exc:  # reported to the user as the check's finding
            box["result"] = exc

    t = threading.Thread(target=target, name="doctor-probe", daemon=True)
    t.start()
    t.join(timeout_s)
    return (not t.is_alive()), box.get("result")


def _read_capture(target: str | int, timeout_s: float) -> np.ndarray:
    """Open ``target`` with OpenCV and read one frame; raises RsuError saying why not."""
    import cv2

    if isinstance(target, str) and "://" in target:
        ms = int(timeout_s * 1000)
        cap = cv2.VideoCapture(
            target,
            cv2.CAP_FFMPEG,
            [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms],
        )
    else:
        cap = cv2.VideoCapture(target)
    try:
        if not cap.isOpened():
            raise RsuError("OpenCV cannot open it")
        ok, frame = cap.read()
        if not ok or frame is None or frame.size == 0:
            raise RsuError("it opened but returned no frame")
        return frame
    finally:
        cap.release()


def _read_sim(cfg: RsuConfig) -> np.ndarray:
    from rsu.sources import open_source

    src = open_source(cfg.source.uri, sim_seed=cfg.source.sim_seed, sim_duration_s=1.0)
    try:
        for frame in src:
            return frame.image
    finally:
        src.close()
    raise RsuError("the simulator produced no frame")


def check_source(cfg: RsuConfig, timeout_s: float) -> tuple[Check, np.ndarray | None]:
    """Open the configured source and read one frame (returned for the detector check)."""
    uri = cfg.source.uri
    shown = _redact(uri)
    if uri.startswith("sim:"):
        what, probe = f"simulated scene {uri}", lambda: _read_sim(cfg)
    elif uri.startswith("usb:"):
        try:
            index = int(uri[4:])
        except ValueError:
            return Check("source", "fail", f"bad USB camera URI {uri!r}: expected usb:N"), None
        dev = Path(f"/dev/video{index}")
        if Path("/dev").is_dir() and not dev.exists():
            return Check(
                "source", "fail", f"USB camera {uri}: {dev} does not exist (is it plugged in?)"
            ), None
        what, probe = f"USB camera {uri}", lambda: _read_capture(index, timeout_s)
    elif "://" in uri:
        what, probe = f"stream {shown}", lambda: _read_capture(uri, timeout_s)
    else:
        path = Path(uri).expanduser()
        if not path.is_file():
            return Check("source", "fail", f"video file {path} does not exist"), None
        what, probe = f"video file {path}", lambda: _read_capture(str(path), timeout_s)
    finished, result = _with_timeout(probe, timeout_s + 1.0)
    if not finished:
        return Check("source", "fail", f"{what}: no frame within {timeout_s:g} s"), None
    if isinstance(result, Exception):
        return Check("source", "fail", f"{what} is not usable: {result}"), None
    h, w = result.shape[:2]
    return Check("source", "ok", f"{what}: read a {w}x{h} frame"), result


def check_detector(cfg: RsuConfig, frame: np.ndarray | None) -> Check:
    """Build the configured detector and run it once (on the source's frame if any)."""
    from rsu.detect import create_detector

    spec = cfg.detector.spec
    try:
        det = create_detector(spec, motion_gate=cfg.detector.motion_gate)
    except RsuError as exc:
        return Check("detector", "fail", f"detector {spec!r} does not load: {exc}")
    except Exception as exc:  # onnxruntime raises its own exception types
        return Check("detector", "fail", f"detector {spec!r} does not load: {exc}")
    image = frame if frame is not None else np.zeros((480, 640, 3), np.uint8)
    try:
        dets = det.detect(image)
    except Exception as exc:  # a model of the wrong shape fails only when it runs
        return Check("detector", "fail", f"detector {spec!r} loads but fails on a frame: {exc}")
    on = "the source's frame" if frame is not None else "a blank frame"
    return Check("detector", "ok", f"{spec} loaded and ran on {on} ({len(dets)} detections)")


def check_keypoints(cfg: RsuConfig) -> Check:
    if not cfg.keypoints.enabled:
        return Check("keypoints", "skip", "keypoints disabled in the config")
    try:
        from keypoints.errors import KeypointError
        from keypoints.infer import KeypointPredictor
    except ImportError as exc:
        return Check("keypoints", "fail", f"the keypoint runtime cannot be imported: {exc}")
    from rsu.pipeline import keypoint_model  # the one the pipeline loads for this detector

    try:
        pred = KeypointPredictor(keypoint_model(cfg), threads=1)
    except KeypointError as exc:
        return Check("keypoints", "fail", f"keypoint model does not load: {exc}")
    return Check("keypoints", "ok", f"keypoint model {pred.path} loaded")


# ---------------------------------------------------------------------------------------
# clock
# ---------------------------------------------------------------------------------------
def _run_tool(argv: Sequence[str]) -> str | None:
    """stdout of a system tool, or None when it is absent, fails or hangs."""
    if shutil.which(argv[0]) is None:
        return None
    try:
        res = subprocess.run(list(argv), capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return res.stdout if res.returncode == 0 else None


def parse_chronyc_tracking(text: str) -> tuple[bool | None, float | None]:
    """(synchronised, offset_s) from ``chronyc tracking`` output (None where absent).

    ``Leap status : Normal`` (or a pending leap second) means synchronised, ``Not
    synchronised`` means not; the offset is ``System time : X seconds fast|slow of NTP
    time`` (signed: positive when the clock is fast).
    """
    fields: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields[key.strip().lower()] = value.strip()
    leap = fields.get("leap status")
    synced = None if leap is None else not leap.lower().startswith("not synchron")
    offset = None
    m = re.match(r"([0-9.eE+-]+) seconds (fast|slow)", fields.get("system time", ""))
    if m:
        offset = float(m.group(1)) * (1.0 if m.group(2) == "fast" else -1.0)
    return synced, offset


def check_clock() -> Check:
    """Ask chrony, then systemd-timesyncd (``timedatectl``); 'unknown' when neither can."""
    out = _run_tool(["chronyc", "-n", "tracking"])
    if out is not None:
        synced, offset = parse_chronyc_tracking(out)
        if synced is False:
            return Check(
                "clock",
                "fail",
                "chrony says the clock is not synchronised; message timestamps will be wrong "
                "(check `chronyc sources` for a reachable NTP server or GPS/PPS refclock)",
            )
        if synced:
            if offset is not None and abs(offset) > MAX_CLOCK_OFFSET_S:
                return Check(
                    "clock",
                    "warn",
                    f"chrony is synchronised but the clock is {offset:+.3f} s off NTP time "
                    f"(more than {MAX_CLOCK_OFFSET_S} s); it is being slewed",
                )
            off = "" if offset is None else f", offset {offset * 1e3:+.2f} ms"
            return Check("clock", "ok", f"chrony: synchronised{off}")
    out = _run_tool(["timedatectl", "show", "-p", "NTPSynchronized", "--value"])
    if out is not None and out.strip() in ("yes", "no"):
        if out.strip() == "yes":
            return Check("clock", "ok", "timedatectl: NTP synchronised")
        return Check(
            "clock",
            "fail",
            "timedatectl says the clock is not NTP-synchronised; message timestamps will be "
            "wrong (install chrony or enable systemd-timesyncd)",
        )
    return Check(
        "clock",
        "unknown",
        "cannot tell whether the clock is synchronised (no answer from chronyc or "
        "timedatectl); check it on the host",
    )


# ---------------------------------------------------------------------------------------
# disk, key, UDP
# ---------------------------------------------------------------------------------------
def _dir_size_bytes(path: Path) -> int:
    total = 0
    for p in path.rglob("*"):
        try:
            if p.is_file():
                total += p.stat().st_size
        except OSError:
            continue
    return total


def check_disk(cfg: RsuConfig) -> Check:
    """The storage folder (or the nearest existing parent the service would create it in)
    is writable and has room for what ``storage.max_mb`` allows beyond what it holds."""
    folder = Path(cfg.storage.path).expanduser().resolve().parent
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        return Check("disk", "fail", f"storage folder {folder}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        return Check("disk", "fail", f"storage folder {existing} is not writable by this user")
    free = shutil.disk_usage(existing).free
    held = _dir_size_bytes(folder) if folder.is_dir() else 0
    need = max(0.0, cfg.storage.max_mb * 1e6 - held)
    where = f"storage {folder}" + ("" if folder == existing else f" (to be created in {existing})")
    if free < need:
        return Check(
            "disk",
            "fail",
            f"{where}: {free / 1e6:.0f} MB free but storage.max_mb allows "
            f"{cfg.storage.max_mb:.0f} MB ({held / 1e6:.0f} MB already used); "
            f"free space or lower storage.max_mb",
        )
    return Check("disk", "ok", f"{where}: {free / 1e9:.1f} GB free, {need / 1e6:.0f} MB needed")


def check_security(cfg: RsuConfig) -> Check:
    path_s = cfg.security.key_file
    if path_s is None:
        return Check("security", "skip", "no HMAC key configured: messages are sent unsigned")
    path = Path(path_s).expanduser()
    try:
        raw = path.read_bytes()
        mode = path.stat().st_mode
    except OSError as exc:
        return Check("security", "fail", f"HMAC key file {path} cannot be read: {exc}")
    text = raw.strip()
    key = raw
    if text and re.fullmatch(rb"[0-9a-fA-F]+", text) and len(text) % 2 == 0:
        key = bytes.fromhex(text.decode())
    if not key:
        return Check("security", "fail", f"HMAC key file {path} is empty")
    key_id = cfg.security.key_id or cfg.rsu_id
    if key_id != cfg.rsu_id:
        return Check(
            "security",
            "fail",
            f"security.key_id is {key_id!r} but rsu_id is {cfg.rsu_id!r}: the "
            "server looks the key up by key id and rejects messages whose rsu_id differs, "
            "so set key_id to the rsu_id",
        )
    problems = []
    if len(key) < MIN_KEY_BYTES:
        problems.append(f"the key is {len(key)} bytes, shorter than {MIN_KEY_BYTES}")
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        problems.append("the file is readable by other users (chmod 600)")
    if problems:
        return Check("security", "warn", f"HMAC key file {path}: " + "; ".join(problems))
    return Check("security", "ok", f"HMAC key {key_id} ({len(key)} bytes) in {path}")


def check_udp(cfg: RsuConfig) -> list[Check]:
    out = []
    for t in cfg.udp.targets:
        try:
            socket.getaddrinfo(t.host, t.port, type=socket.SOCK_DGRAM)
        except OSError as exc:
            why = f"UDP target {t.host}:{t.port} does not resolve: {exc}"
            out.append(Check("udp", "fail", why))
        else:
            out.append(Check("udp", "ok", f"UDP target {t.host}:{t.port} resolves"))
    return out


# ---------------------------------------------------------------------------------------
# network: Zenoh endpoints, back-office server
# ---------------------------------------------------------------------------------------
def parse_endpoint(endpoint: str) -> tuple[str, str, int | None]:
    """``proto/address[?metadata][#config]`` → (proto, host or path, port or None).

    ``tcp/10.0.0.1:7447``, ``tls/router.example:7447``, ``tcp/[::1]:7447``,
    ``unixsock-stream//run/zenoh.sock``. Raises ValueError for a malformed endpoint.
    """
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise ValueError(f"Zenoh endpoint {endpoint!r} is not of the form proto/address")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if proto.startswith("unixsock"):
        return proto, address, None
    m = re.fullmatch(r"\[([^\]]+)\]:(\d+)|([^:\[\]]+):(\d+)", address)
    if not m:
        raise ValueError(f"Zenoh endpoint {endpoint!r}: expected host:port after {proto}/")
    host = m.group(1) or m.group(3)
    port = int(m.group(2) or m.group(4))
    if not 0 < port < 65536:
        raise ValueError(f"Zenoh endpoint {endpoint!r}: port {port} out of range")
    return proto, host, port


def tcp_reachable(host: str, port: int, timeout_s: float) -> str | None:
    """None when a TCP connection to host:port succeeds, else why it failed (in words)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except TimeoutError:
        return f"no answer within {timeout_s:g} s"
    except ConnectionRefusedError:
        return "connection refused (nothing listening on that port)"
    except socket.gaierror as exc:
        return f"host name does not resolve ({exc.strerror})"
    except OSError as exc:
        return exc.strerror or str(exc)


def _endpoint_list(value: Any, mode: str) -> list[str]:
    """Zenoh 1.x accepts ``connect/endpoints`` as a list or as ``{mode: [...]}``."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(v) for v in value or []]


def check_zenoh(cfg: RsuConfig, timeout_s: float) -> list[Check]:
    z = cfg.zenoh
    if not z.enabled:
        return [Check("zenoh", "skip", "Zenoh publishing disabled in the config")]
    from rsu.transports import zenoh_config

    if z.config_file and not Path(z.config_file).expanduser().is_file():
        return [Check("zenoh", "fail", f"Zenoh config file {z.config_file} does not exist")]
    try:
        conf = zenoh_config(z.mode, z.connect, z.listen, z.multicast_scouting, z.config_file)
        connect = _endpoint_list(json.loads(conf.get_json("connect/endpoints")), z.mode)
    except RsuError as exc:
        return [Check("zenoh", "fail", str(exc))]
    except Exception as exc:  # zenoh raises its own error type for a bad JSON5 file
        src = f"config file {z.config_file}" if z.config_file else "settings"
        why = re.sub(r" at \S+\.rs:\d+\.?$", "", str(exc))  # drop zenoh's Rust source path
        return [Check("zenoh", "fail", f"Zenoh {src} cannot be used: {why}")]
    if not connect:
        if z.mode == "client" and not z.multicast_scouting:
            return [
                Check(
                    "zenoh",
                    "fail",
                    "client mode with no connect endpoint and multicast scouting off: "
                    "this unit can reach no router",
                )
            ]
        how = "multicast scouting" if z.multicast_scouting else "peers connecting to it"
        return [Check("zenoh", "ok", f"{z.mode} mode, no connect endpoints (relies on {how})")]
    out = []
    for ep in connect:
        try:
            proto, host, port = parse_endpoint(ep)
        except ValueError as exc:
            out.append(Check("zenoh", "fail", str(exc)))
            continue
        if proto.startswith("unixsock"):
            ok = Path(host).exists()
            found = "exists" if ok else "is missing"
            out.append(Check("zenoh", "ok" if ok else "fail", f"{ep}: socket {found}"))
        elif proto in ("tcp", "tls", "ws") and port is not None:
            why = tcp_reachable(host, port, timeout_s)
            if why is None:
                out.append(Check("zenoh", "ok", f"{ep} is reachable"))
            else:
                out.append(Check("zenoh", "fail", f"Zenoh endpoint {ep} is unreachable: {why}"))
        else:
            out.append(Check("zenoh", "skip", f"{ep}: {proto} endpoints are not checked"))
    return out


def check_server(cfg: RsuConfig, timeout_s: float) -> Check:
    base = cfg.backhaul.url
    if not base:
        return Check("server", "skip", "no back-haul configured (backhaul.url unset)")
    url = base.rstrip("/") + "/api/v1/healthz"
    if not url.startswith(("http://", "https://")):
        return Check("server", "fail", f"backhaul.url {base!r} is not an http(s):// URL")
    req = urllib.request.Request(url, headers={"Accept": "application/json"})
    if cfg.backhaul.token:
        req.add_header("Authorization", f"Bearer {cfg.backhaul.token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            body = resp.read(65536)
    except urllib.error.HTTPError as exc:
        return Check("server", "fail", f"server {url} answered HTTP {exc.code} {exc.reason}")
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        if isinstance(reason, ConnectionRefusedError):
            reason = "connection refused (nothing listening on that port)"
        elif isinstance(reason, TimeoutError):
            reason = f"no answer within {timeout_s:g} s"
        elif isinstance(reason, OSError) and reason.strerror:
            reason = reason.strerror
        return Check("server", "fail", f"server {url} is unreachable: {reason}")
    try:
        status = json.loads(body).get("status")
    except (ValueError, AttributeError):
        return Check("server", "fail", f"server {url} did not answer with a JSON health document")
    if status == "ok":
        return Check("server", "ok", f"server {url}: status ok")
    return Check("server", "warn", f"server {url}: status {status!r}")
