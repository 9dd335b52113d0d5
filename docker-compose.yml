# LAMP service with a named volume for LAMP_DATA_DIR (database, bundles, demo cache).
#
#   docker compose up --build                       # SQLite in the volume (default)
#   docker compose --profile postgres up --build lamp-postgres   # PostgreSQL variant
#   docker compose --profile postgres --profile replicas up --build --scale lamp-replica=3   # N replicas
#                                                     # behind the `lb` load balancer on 127.0.0.1:8002
#
# Set LAMP_ADMIN_KEYS (comma-separated, >= 16 characters each) to enable /v1/admin.
# Ports are published on 127.0.0.1 only; put a TLS proxy in front for remote clients.
#
# Maps built from real images need the open_clip weights their encoder names: put the
# checkpoint in ./weights (or LAMP_WEIGHTS_DIR), mounted read-only at /weights, and set
# LAMP_CLIP_CHECKPOINT=/weights/<file> (e.g. open_clip_model.safetensors). Without them such
# maps answer 503 ENCODER_UNAVAILABLE; the simulated demo needs no weights.
#
# Memory: one worker measured 1.06 GB resident when ready and 1.47 GB after 64 clients on the
# city level (benchmarks/results/service_city.md), 1.3 GB a worker with two workers on the
# small demo (service_small_workers2.md). LAMP_MEM_LIMIT (default 2g) is per container: raise
# it by about 1.5g for each extra LAMP_WORKERS and for sites larger than the city level.

x-lamp: &lamp
  build: .
  image: lamp:latest
  restart: unless-stopped
  stop_grace_period: 15s
  mem_limit: ${LAMP_MEM_LIMIT:-2g}
  mem_reservation: ${LAMP_MEM_RESERVATION:-1300m}

x-lamp-env: &lamp-env
  LAMP_ADMIN_KEYS: ${LAMP_ADMIN_KEYS:-}
  LAMP_DEMO_PRESET: ${LAMP_DEMO_PRESET:-small}
  LAMP_LOG_LEVEL: ${LAMP_LOG_LEVEL:-info}
  LAMP_VIEWER: ${LAMP_VIEWER:-1}
  LAMP_WORKERS: ${LAMP_WORKERS:-1}
  LAMP_CLIP_CHECKPOINT: ${LAMP_CLIP_CHECKPOINT:-}

x-weights: &weights "${LAMP_WEIGHTS_DIR:-./weights}:/weights:ro"

services:
  lamp:
    <<: *lamp
    environment:
      <<: *lamp-env
    ports:
      - "127.0.0.1:8000:8000"   # HTTP API (/docs, /v1/query, /readyz, /metrics)
      - "127.0.0.1:8080:8080"   # viser 3D viewer
    volumes:
      - lamp-data:/data
      - *weights

  # PostgreSQL variant: same image, database rows in PostgreSQL, bundle files still in
  # its own data volume. Only the URL changes.
  lamp-postgres:
    <<: *lamp
    profiles: ["postgres"]
    environment:
      <<: *lamp-env
      LAMP_DATABASE_URL: postgresql+psycopg://lamp:${POSTGRES_PASSWORD:-lamp}@postgres:5432/lamp
    ports:
      - "127.0.0.1:8001:8000"
      - "127.0.0.1:8081:8080"
    volumes:
      - lamp-pg-data:/data
      - *weights
    depends_on:
      postgres:
        condition: service_healthy

  # Scaled replicas on the same PostgreSQL (docs/scale-out.md): maps come from the database,
  # so each container keeps its data dir in its own writable layer; host ports are picked by
  # Docker (`docker compose port --index N lamp-replica 8000`); clients use the `lb` below.
  #   docker compose --profile postgres --profile replicas up --build --scale lamp-replica=3
  lamp-replica:
    <<: *lamp
    profiles: ["replicas"]
    environment:
      <<: *lamp-env
      LAMP_DATABASE_URL: postgresql+psycopg://lamp:${POSTGRES_PASSWORD:-lamp}@postgres:5432/lamp
      LAMP_VIEWER: "0"
    ports:
      - "127.0.0.1::8000"
    volumes:
      - *weights
    depends_on:
      postgres:
        condition: service_healthy

  # HAProxy in front of the replicas (deploy/haproxy.cfg): finds every scaled replica through
  # Docker's DNS, sends traffic only to those whose GET /readyz answers 200 (checked every 3 s),
  # least connections first. Stats page on 127.0.0.1:8404.
  lb:
    image: haproxy:2.8.5-alpine
    profiles: ["replicas"]
    restart: unless-stopped
    mem_limit: 256m
    volumes:
      - ./deploy/haproxy.cfg:/usr/local/etc/haproxy/haproxy.cfg:ro
    ports:
      - "127.0.0.1:8002:8000"
      - "127.0.0.1:8404:8404"
    depends_on:
      - lamp-replica

  postgres:
    image: postgres:16-alpine
    profiles: ["postgres"]
    restart: unless-stopped
    environment:
      POSTGRES_USER: lamp
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-lamp}
      POSTGRES_DB: lamp
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U lamp -d lamp"]
      interval: 5s
      timeout: 3s
      retries: 20

volumes:
  lamp-data:
  lamp-pg-data:
  pg-data:
