# syntax=docker/dockerfile:1
# One image for both roles of volseg: the HTTP API (`volseg serve --no-worker`) and the Celery
# worker (`volseg worker`).  Non-root, read-only friendly (writes only the store and /tmp).
#   docker build -t volseg .
#   docker compose up            (see docker-compose.yml)

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# compilers only for a dependency without a wheel for this platform
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY volseg ./volseg
COPY service ./service
COPY worker ./worker
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --upgrade pip \
    && /opt/venv/bin/pip install .

# --------------------------------------------------------------------------- runtime
FROM ${PYTHON_IMAGE}
ENV PATH=/opt/venv/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    VOLSEG_STORE=/data/store \
    VOLSEG_HOST=0.0.0.0 \
    VOLSEG_PORT=8000
RUN groupadd --system --gid 10001 volseg \
    && useradd --system --uid 10001 --gid volseg --home-dir /home/volseg --create-home \
       --shell /usr/sbin/nologin volseg \
    && mkdir -p /data/store \
    && chown volseg:volseg /data/store
COPY --from=build /opt/venv /opt/venv
WORKDIR /home/volseg
USER volseg:volseg
# the artifact store, shared by the API and every worker (a named volume under Compose)
VOLUME ["/data/store"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
CMD ["volseg", "serve", "--no-worker"]
