# hpinn deployment: API + training worker on PostgreSQL.
#
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml exec api hpinn keys create --scope admin
#
# api       `hpinn serve`: predictions, registry, datasets, job submission. HPINN_JOB_EXECUTOR is
#           "worker", so the API process never trains: it only writes queued jobs.
# worker    `hpinn worker`: claims queued jobs from PostgreSQL (FOR UPDATE SKIP LOCKED) and runs
#           each in a spawned child process; scale with `--scale worker=N`.
# postgres  the database, which is also the job queue.
#
# api and worker share the volume `hpinn-data` (HPINN_DATA_DIR): uploaded datasets, training
# output and registered model versions live there, so both must see the same files.
# Set POSTGRES_PASSWORD in the environment or an .env file next to this one for anything but a
# trial run.

name: hpinn

x-hpinn-common: &hpinn-common
  build:
    context: ..
    dockerfile: Dockerfile
  image: hpinn:latest
  restart: unless-stopped
  volumes:
    - hpinn-data:/var/lib/hpinn
  environment: &hpinn-env
    HPINN_ENV: production
    HPINN_DATABASE_URL: postgresql+psycopg://hpinn:${POSTGRES_PASSWORD:-hpinn}@postgres:5432/hpinn
    HPINN_DATA_DIR: /var/lib/hpinn
    HPINN_JOB_EXECUTOR: worker
    HPINN_LOG_LEVEL: info

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: hpinn
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-hpinn}
      POSTGRES_DB: hpinn
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U hpinn -d hpinn"]
      interval: 5s
      timeout: 3s
      retries: 20

  api:
    <<: *hpinn-common
    command: ["hpinn", "serve"]
    ports:
      - "${HPINN_PUBLISH_PORT:-8000}:8000"
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
      interval: 15s
      timeout: 5s
      start_period: 60s
      retries: 3

  worker:
    <<: *hpinn-common
    command: ["hpinn", "worker"]
    environment:
      <<: *hpinn-env
      # The api applies the migrations; the worker starts once the api is healthy.
      HPINN_MIGRATE: "0"
    depends_on:
      postgres:
        condition: service_healthy
      api:
        condition: service_healthy
    # The worker serves no HTTP; its liveness is the job heartbeat in the database.
    healthcheck:
      disable: true

volumes:
  postgres-data:
  hpinn-data:
