# The back office: a Zenoh router for the RSUs to attach to, and rsu-server archiving what
# arrives over Zenoh, UDP and HTTP.
#
#   cp deploy/config/server.example.yaml /etc/rsu/server.yaml        # edit keys and tokens
#   SERVER_CONFIG=/etc/rsu/server.yaml docker compose -f deploy/compose.yaml up -d --build
#   curl -s http://localhost:8080/api/v1/healthz
#
# The RSUs connect to tcp/<this host>:7447 (rsu.yaml zenoh.connect, or mode client for a
# city deployment), send UDP to <this host>:5005 and back-haul over HTTP to :8080.
# With `--profile city` two archivers on disjoint partitions of rsu/** run beside the
# server (deploy/zenoh/README.md); stop the catch-all server's Zenoh subscriber then
# (zenoh.enabled: false) or every message is archived twice.

name: rsu-backoffice

services:
  zenoh-router:
    # The Zenoh router daemon; keep its version in step with the eclipse-zenoh Python
    # package the RSUs run (1.x speak to each other, 0.x do not).
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/city/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447/tcp"
    restart: unless-stopped

  rsu-server:
    build:
      context: ..
      dockerfile: Dockerfile
      target: server
    image: rsu-server:latest
    # server.yaml: zenoh.mode client, zenoh.connect [tcp/zenoh-router:7447].
    command: ["--config", "/etc/rsu/server.yaml"]
    volumes:
      # The example (placeholder keys and tokens) unless SERVER_CONFIG names the real one.
      - ${SERVER_CONFIG:-./config/server.example.yaml}:/etc/rsu/server.yaml:ro
      - archive:/var/lib/rsu-server
    ports:
      - "8080:8080/tcp"
      - "5005:5005/udp"
    depends_on:
      - zenoh-router
    restart: unless-stopped

  archiver-district-a:
    profiles: ["city"]
    image: rsu-server:latest
    command: ["--config", "/etc/rsu/archiver.yaml", "--zenoh-connect", "tcp/zenoh-router:7447"]
    volumes:
      - ./config/city/archiver-district-a.yaml:/etc/rsu/archiver.yaml:ro
      - archive:/var/lib/rsu-server
    ports:
      - "8081:8081/tcp"
    environment:
      RSU_HEALTH_URL: http://127.0.0.1:8081/api/v1/healthz
    depends_on:
      - zenoh-router
      - rsu-server
    restart: unless-stopped

  archiver-district-b:
    profiles: ["city"]
    image: rsu-server:latest
    command: ["--config", "/etc/rsu/archiver.yaml", "--zenoh-connect", "tcp/zenoh-router:7447"]
    volumes:
      - ./config/city/archiver-district-b.yaml:/etc/rsu/archiver.yaml:ro
      - archive:/var/lib/rsu-server
    ports:
      - "8082:8082/tcp"
    environment:
      RSU_HEALTH_URL: http://127.0.0.1:8082/api/v1/healthz
    depends_on:
      - zenoh-router
      - rsu-server
    restart: unless-stopped

volumes:
  archive:
