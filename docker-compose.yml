# NMES-RISE in production: PostgreSQL, Redis, a one-shot migration, the API (several processes),
# workers (docker compose up -d --scale worker=N) and a simulated bridge (profile "bridge").
# Configuration by environment: put SECRET_KEY and POSTGRES_PASSWORD (and the optional
# variables of docs/deploy.md) in a .env file beside this one. tests/deploy/test_compose.py
# checks this file against the settings the app reads.
name: nmes-rise

x-app: &app
  image: nmes-rise:${NMES_IMAGE_TAG:-latest}
  build: .
  environment: &app-env
    NMES_ENV: production
    SECRET_KEY: ${SECRET_KEY:?set SECRET_KEY in .env (e.g. openssl rand -hex 32)}
    DATABASE_URL: postgresql+psycopg://nmes:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@postgres:5432/nmes
    REDIS_URL: redis://redis:6379/0
    NMES_DATA_DIR: /data
    NMES_LOG_FORMAT: json
    NMES_LOG_LEVEL: ${NMES_LOG_LEVEL:-INFO}
    NMES_TRAINING_CONFIG: ${NMES_TRAINING_CONFIG:-default}
  volumes:
    - app-data:/data
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: nmes
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
      POSTGRES_DB: nmes
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U nmes -d nmes"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  # the schema is upgraded here, once, before any API or worker starts (never by the API)
  migrate:
    <<: *app
    command: ["nmes", "migrate"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  api:
    <<: *app
    command: ["nmes", "serve", "--host", "0.0.0.0", "--port", "8000",
              "--workers", "${NMES_API_PROCESSES:-2}", "--no-migrate"]
    ports:
      - "${NMES_HTTP_PORT:-8000}:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=3).status != 200)"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s

  worker:
    <<: *app
    command: ["nmes", "worker", "--concurrency", "1"]
    depends_on:
      migrate:
        condition: service_completed_successfully
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "celery -A workers.app:app inspect ping -d celery@$$HOSTNAME --timeout 10"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s
    # warm shutdown: the running job finishes (or goes back to the queue) before the stop
    stop_grace_period: 2m

  # a virtual knee instead of a stimulator; needs the token of a device made in the admin pages
  bridge:
    image: nmes-rise:${NMES_IMAGE_TAG:-latest}
    build: .
    profiles: ["bridge"]
    command: ["nmes", "bridge", "--backend", "http://api:8000", "--simulated", "sci",
              "--seed", "${NMES_BRIDGE_SEED:-1}", "--journal", "/journal/bridge-journal.sqlite3"]
    environment:
      NMES_DEVICE_TOKEN: ${NMES_DEVICE_TOKEN:-}
    volumes:
      - bridge-journal:/journal
    depends_on:
      api:
        condition: service_healthy
    # SIGINT ends a run safely (stimulation off within one tick) and drains the uploads
    stop_signal: SIGINT
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  pg-data:
  redis-data:
  app-data:
  bridge-journal:
