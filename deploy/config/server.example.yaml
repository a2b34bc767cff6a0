# Example back-office configuration for `rsu-server --config /etc/rsu/server.yaml`
# (schema: server/config.py). Every field is listed with a comment; command-line flags
# (--archive, --udp-port, --http-port, --zenoh-listen, --zenoh-connect) override it.
# Unknown or misspelt fields are rejected at start with the field's name.

archive:
  # Archive root: <path>/<rsu_id>/<YYYY-MM-DD>/<HH>.csv (+ .warnings.csv, images/).
  path: /var/lib/rsu-server/archive
  # Buffered rows are written to disk at least this often, s.
  flush_interval_s: 0.5
  # An hour file is closed (fsync, manifest) this long after its UTC hour ends, s; late
  # messages from units that were offline still land in the right hour until then.
  close_grace_s: 120.0
  # A past hour reopened by late (store-and-forward) data closes again after this idle time, s.
  idle_close_s: 10.0
  # gzip hour files once closed (the REST API still serves them).
  gzip_closed: false
  # Delete dates older than this many days; null = keep everything.
  retention_days: 365
  # Delete the oldest dates beyond this total size, bytes (at least 1 MiB); null = no bound.
  max_disk_bytes: 500000000000
  # Recent data kept in memory for the live views (dashboard, /rsus), s.
  live_window_s: 120.0

udp:
  # Run the UDP receiver (the units' `udp.targets` point here).
  enabled: true
  # Address to bind the UDP receiver to.
  host: 0.0.0.0
  # UDP port (0 = any free port; useful only in tests).
  port: 5005
  # Requested SO_RCVBUF, bytes; a large buffer absorbs bursts without loss. Linux caps it at
  # net.core.rmem_max: raise that too (sysctl -w net.core.rmem_max=33554432).
  rcvbuf_bytes: 33554432
  # A chunked message still incomplete after this long is dropped, s.
  reassembly_timeout_s: 5.0
  # Chunked messages being reassembled at once (bounds memory under loss).
  max_pending_messages: 4096

http:
  # Address of the REST API (/api/v1/...) and the dashboard.
  host: 0.0.0.0
  # HTTP port; the health check is GET /api/v1/healthz on it.
  port: 8080

zenoh:
  # Subscribe to the units over Zenoh (in addition to UDP and HTTP ingest).
  enabled: true
  # peer: the units connect to this server directly; client: attach to a Zenoh router
  # (deploy/compose.yaml and the city deployment use a router).
  mode: client
  # Endpoints to listen on (peer mode), e.g. tcp/0.0.0.0:7447; empty in client mode.
  listen: []
  # Routers (client mode) or peers to connect to.
  connect:
    - tcp/zenoh-router:7447
  # What to archive: rsu/** for everything, or one partition per archiver instance such as
  # rsu/district-a-$*/** (deploy/zenoh/README.md explains the partitioning).
  key_expr: rsu/**
  # Discover peers by UDP multicast (off: only the endpoints above).
  multicast_scouting: false
  # Zenoh's transport/link/tls section, used by tls/HOST:PORT endpoints (see
  # deploy/zenoh/README.md): root_ca_certificate, listen_private_key, listen_certificate,
  # enable_mtls, connect_private_key, connect_certificate. null: plain tcp/ only.
  tls: null

auth:
  # HMAC-SHA256 secret per rsu_id, the same bytes as that unit's security.key_file: UTF-8
  # text, or hex prefixed with 'hex:'. Keep this file mode 0600 (it holds secrets).
  hmac_keys:
    # <rsu_id>: <secret>. A placeholder: make each unit's with `openssl rand -hex 32`.
    district-a-001: hex:00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff
  # Reject unsigned messages; null = reject them whenever any key is configured.
  require_signed: null
  # Signed messages whose ts is further than this from the server's clock are replays, s.
  replay_window_s: 300.0
  # Recent sequence numbers remembered per stream (duplicates are dropped).
  sequence_window: 4096
  # Bearer tokens allowed to use HTTP ingest, image upload and retention (the units'
  # backhaul.token).
  write_tokens:
    - change-me-ingest-token
  # Bearer tokens for reads; empty = the REST API is open to read.
  read_tokens: []

limits:
  # Largest accepted message after reassembly, bytes.
  max_message_bytes: 16777216
  # Messages whose ts is this far ahead of the server's clock are rejected, s (a unit with
  # a wrong clock shows up here: see deploy/JETSON_PI.md "Time").
  max_future_s: 60.0
