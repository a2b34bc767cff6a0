# An RSU of a city deployment (deploy/zenoh/README.md, deployment (b)): a Zenoh client of
# the regional router. Fields left out keep the defaults documented in
# deploy/config/rsu.example.yaml; a real unit also sets source, detector, geo and safety.

# The district prefix selects the archiver partition: rsu/district-a-$*/** archives it.
rsu_id: district-a-017

source:
  # The pole's camera.
  uri: rtsp://rsu:change-me@192.168.10.20:554/stream1

zenoh:
  # Publish over Zenoh.
  enabled: true
  # A client of the regional router: the router routes, the pole only publishes.
  mode: client
  # Regional routers, first reachable wins (these override config_file's endpoints).
  connect:
    - tcp/router-a.city.example:7447
    - tcp/router-b.city.example:7447
  # A client listens on nothing.
  listen: []
  # Routers are configured, not discovered.
  multicast_scouting: false
  # TLS settings etc. (deploy/zenoh/city/rsu-client-tls.json5 for mutual TLS).
  config_file: /etc/rsu/zenoh.json5

security:
  # Per-unit HMAC key; the archiver of district a holds the same secret under auth.hmac_keys.
  key_file: /etc/rsu/hmac.key
  # Key identifier: the rsu_id (the server checks that they match).
  key_id: district-a-017

backhaul:
  # No HTTP back-haul: the archivers receive everything over Zenoh.
  url: null

metrics:
  # /metrics and /healthz for the health checks.
  port: 9100
  # Reachable by the city's Prometheus.
  host: 0.0.0.0
