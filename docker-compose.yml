# LAMP service with a named volume for LAMP_DATA_DIR (database, bundles, demo cache).
#
#   docker compose up --build                       # SQLite in the volume (default)
#   docker compose --profile postgres up --build lamp-postgres   # PostgreSQL variant
#   docker compose --profile postgres --profile replicas up --build --scale lamp-replica=3   # N replicas
#
# Set LAMP_ADMIN_KEYS (comma-separated, >= 16 characters each) to enable /v1/admin.
# Ports are published on 127.0.0.1 only; put a TLS proxy in front for remote clients.

x-lamp: &lamp
  build: .
  image: lamp:latest
  restart: unless-stopped
  stop_grace_period: 15s

x-lamp-env: &lamp-env
  LAMP_ADMIN_KEYS: ${LAMP_ADMIN_KEYS:-}
  LAMP_DEMO_PRESET: ${LAMP_DEMO_PRESET:-small}
  LAMP_LOG_LEVEL: ${LAMP_LOG_LEVEL:-info}
  LAMP_VIEWER: ${LAMP_VIEWER:-1}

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
    depends_on:
      postgres:
        condition: service_healthy

  # Scaled replicas on the same PostgreSQL (docs/scale-out.md): maps come from the database,
  # so each container keeps its data dir in its own writable layer; host ports are picked by
  # Docker (`docker compose port --index N lamp-replica 8000`). Put a load balancer in front.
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
    depends_on:
      postgres:
        condition: service_healthy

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
