# syntax=docker/dockerfile:1
#
# Images of the roadside unit (`edge`, runs `rsu run`) and of the back office (`server`,
# runs `rsu-server`), for linux/amd64 and linux/arm64:
#
#   docker buildx build --platform linux/amd64,linux/arm64 --target edge   -t rsu-edge .
#   docker buildx build --platform linux/amd64,linux/arm64 --target server -t rsu-server .
#
# Jetson (JetPack 6, L4T r36): build the edge target on an L4T base with the GPU build of
# onnxruntime from the Jetson wheel index of your JetPack release (not on PyPI):
#
#   docker buildx build --platform linux/arm64 --target edge \
#     --build-arg EDGE_BASE=nvcr.io/nvidia/l4t-jetpack:r36.4.0 \
#     --build-arg ONNXRUNTIME_PACKAGE=onnxruntime-gpu \
#     --build-arg PIP_EXTRA_INDEX_URL=<the Jetson wheel index for your JetPack> \
#     -t rsu-edge:jetson .
#
# onnxruntime-gpu always contains the CPU execution provider too, so a model or an operator
# the GPU cannot run falls back to the CPU (deploy/JETSON_PI.md: what uses the GPU today).
# Without those build arguments the edge image uses the CPU onnxruntime from PyPI.
#
# Runtime images hold no torch (it is only for training the keypoint model): the package
# is installed --no-deps from a wheel, its dependencies from lists generated from
# pyproject.toml (deploy/docker/requirements.py), and each stage fails to build if torch
# is importable.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm
ARG EDGE_BASE=${PYTHON_IMAGE}

# ---- builder: the rsu wheel (pure Python) and the runtime requirement lists --------------
# The wheel is architecture-independent, so this stage runs on the build machine's own
# platform even when cross-building for arm64 (no emulation).
FROM --platform=$BUILDPLATFORM ${PYTHON_IMAGE} AS builder
WORKDIR /src
COPY pyproject.toml README.md ./
COPY calibration/ calibration/
COPY keypoints/ keypoints/
COPY rsu/ rsu/
COPY server/ server/
COPY deploy/docker/requirements.py /tmp/requirements.py
RUN python3 -m pip wheel --no-cache-dir --no-deps --wheel-dir /dist . \
    && python3 /tmp/requirements.py pyproject.toml /dist

# ---- edge: `rsu run` on the pole -----------------------------------------------------------
FROM ${EDGE_BASE} AS edge
# onnxruntime (CPU, PyPI) by default; onnxruntime-gpu on a Jetson base. A build argument is
# in the environment of RUN steps only, so the index URL is not kept in the image.
ARG ONNXRUNTIME_PACKAGE=onnxruntime
ARG PIP_EXTRA_INDEX_URL=
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RSU_HEALTH_URL=http://127.0.0.1:9100/healthz
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
# python:*-slim has pip; an L4T base may not. Whatever the base, the video group must
# exist for USB cameras (docker run --device /dev/video0 --group-add video).
# hadolint ignore=DL3008
RUN if ! python3 -m pip --version >/dev/null 2>&1; then \
        apt-get update \
        && apt-get install -y --no-install-recommends python3-pip \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && (getent group video >/dev/null || groupadd --system video) \
    && groupadd --system --gid 10001 rsu \
    && useradd --system --uid 10001 --gid rsu --groups video \
        --home-dir /var/lib/rsu --shell /usr/sbin/nologin rsu \
    && install -d -o rsu -g rsu -m 0750 /var/lib/rsu \
    && install -d -m 0755 /etc/rsu
COPY --from=builder /dist/ /tmp/dist/
# The onnxruntime distribution is chosen by a build argument, so it cannot be pinned here;
# pyproject.toml bounds the rest (edge.txt).
# hadolint ignore=DL3013
RUN python3 -m pip install --no-cache-dir -r /tmp/dist/edge.txt "${ONNXRUNTIME_PACKAGE}" \
    && python3 -m pip install --no-cache-dir --no-deps /tmp/dist/rsu-*.whl \
    && rm -rf /tmp/dist \
    && if python3 -c "import torch" 2>/dev/null; then \
        echo "torch must not be in a runtime image" >&2; exit 1; \
    fi \
    && python3 -c "import cv2, onnxruntime, rsu.cli.main; print(onnxruntime.get_available_providers())"
COPY deploy/config/rsu.example.yaml /usr/share/rsu/rsu.example.yaml
COPY deploy/zenoh/ /usr/share/rsu/zenoh/
WORKDIR /var/lib/rsu
VOLUME ["/var/lib/rsu"]
# 7447: Zenoh (vehicles connect to the unit); 9100: /metrics and /healthz (metrics.port).
EXPOSE 7447/tcp 9100/tcp
USER 10001:10001
# Needs metrics.port: 9100 in rsu.yaml (the example sets it).
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python3", "-c", "import os, urllib.request; urllib.request.urlopen(os.environ['RSU_HEALTH_URL'], timeout=4)"]
ENTRYPOINT ["rsu"]
# Mount the unit's config at /etc/rsu/rsu.yaml (start from /usr/share/rsu/rsu.example.yaml).
CMD ["run", "--config", "/etc/rsu/rsu.yaml"]

# ---- server: `rsu-server`, the back office ------------------------------------------------
# Only what the server imports (server.txt): no OpenCV, onnxruntime, SciPy or pyproj.
FROM ${PYTHON_IMAGE} AS server
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RSU_HEALTH_URL=http://127.0.0.1:8080/api/v1/healthz
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN groupadd --system --gid 10002 rsu-server \
    && useradd --system --uid 10002 --gid rsu-server \
        --home-dir /var/lib/rsu-server --shell /usr/sbin/nologin rsu-server \
    && install -d -o rsu-server -g rsu-server -m 0750 /var/lib/rsu-server \
    && install -d -m 0755 /etc/rsu
COPY --from=builder /dist/ /tmp/dist/
RUN python3 -m pip install --no-cache-dir -r /tmp/dist/server.txt \
    && python3 -m pip install --no-cache-dir --no-deps /tmp/dist/rsu-*.whl \
    && rm -rf /tmp/dist \
    && if python3 -c "import torch" 2>/dev/null; then \
        echo "torch must not be in a runtime image" >&2; exit 1; \
    fi \
    && python3 -c "import server.cli, server.service"
COPY deploy/config/server.example.yaml /usr/share/rsu/server.example.yaml
WORKDIR /var/lib/rsu-server
VOLUME ["/var/lib/rsu-server"]
# 8080: REST API and dashboard; 5005/udp: UDP ingest; 7447: Zenoh when listening (peer mode).
EXPOSE 8080/tcp 5005/udp 7447/tcp
USER 10002:10002
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python3", "-c", "import json, os, sys, urllib.request; sys.exit(json.load(urllib.request.urlopen(os.environ['RSU_HEALTH_URL'], timeout=4)).get('status') != 'ok')"]
ENTRYPOINT ["rsu-server"]
# Works without a config file (UDP 5005, HTTP 8080); deploy/compose.yaml passes --config.
CMD ["--archive", "/var/lib/rsu-server/archive"]
