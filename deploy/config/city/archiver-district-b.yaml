# One archiver instance of a city deployment (deploy/zenoh/README.md, deployment (b)):
# an rsu-server that attaches to the regional Zenoh router as a client and archives only
# the units whose rsu_id starts with "district-b-". Run one instance per partition; the
# partitions are disjoint, so every message is archived exactly once. Fields left out
# keep the defaults documented in deploy/config/server.example.yaml.

archive:
  # Each instance owns its own archive root (or a shared volume: the rsu_ids never overlap).
  path: /var/lib/rsu-server/archive-district-b

udp:
  # City units send over Zenoh only; UDP ingest is for single-unit deployments.
  enabled: false

http:
  # REST API of this partition (put a reverse proxy in front to serve all partitions).
  host: 0.0.0.0
  # One port per instance when several run on one host.
  port: 8082

zenoh:
  # Subscribe over Zenoh.
  enabled: true
  # Attach to the regional router(s) as a client.
  mode: client
  # The regional routers (the first that answers is used).
  connect:
    - tcp/router-a.city.example:7447
    - tcp/router-b.city.example:7447
  # This instance's partition: '$*' matches the rest of one key chunk, so this selects
  # rsu/district-b-001/objects, rsu/district-b-117/status, ... and nothing of other districts.
  # (A bare '*' may not follow other characters in a chunk: rsu/district-b-*/** is invalid.)
  key_expr: rsu/district-b-$*/**
  # Routers are configured, not discovered.
  multicast_scouting: false
