# volseg in production: the API, workers and Redis, with the artifact store on a shared volume.
#   docker compose up --build            # http://localhost:8000/docs
#   docker compose up --scale worker=4   # more workers
# Checked without a Docker engine: see docs/service.md ("How the Docker files were checked").

x-volseg: &volseg
  build: .
  image: volseg:latest
  environment: &volseg-env
    VOLSEG_REDIS_URL: redis://redis:6379/0
    VOLSEG_STORE: /data/store
    VOLSEG_LOG_LEVEL: info
  volumes:
    - store:/data/store
  # read-only root: the store volume and the /tmp tmpfs are the only writable places
  read_only: true
  tmpfs:
    - /tmp
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7-alpine
    # Celery's queues and our job records must never be evicted; AOF keeps queued jobs across restarts
    command: ["redis-server", "--maxmemory-policy", "noeviction", "--appendonly", "yes", "--save", ""]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *volseg
    command: ["volseg", "serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 15s
      timeout: 5s
      start_period: 20s
      retries: 3

  worker:
    <<: *volseg
    # all three queues; an eigensolve-only pool on a bigger machine: `volseg worker --queues eigensolve`
    command: ["volseg", "worker", "--hostname", "volseg@%h", "--concurrency", "1"]
    environment:
      <<: *volseg-env
      VOLSEG_WORKER_CONCURRENCY: "1"
    stop_grace_period: 2m
    deploy:
      replicas: 2
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping --destination volseg@$${HOSTNAME} --timeout 5 > /dev/null"]
      interval: 30s
      timeout: 15s
      start_period: 30s
      retries: 3

volumes:
  store:
  redis-data:
