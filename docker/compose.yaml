# hpinn distributed deployment: two API replicas behind a reverse proxy and two training
# workers, sharing nothing but PostgreSQL.
#
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml exec api-a hpinn keys create --scope admin
#
# proxy     nginx on ${HPINN_PUBLISH_PORT:-8000}: round robin over api-a and api-b; a replica
#           that refuses or fails a connection is skipped for the next one (docker/nginx.conf).
# api-a/b   `hpinn serve`: predictions, registry, datasets, job submission. HPINN_JOB_EXECUTOR
#           is "worker", so an API process never trains: it only writes queued jobs.
# worker    `hpinn worker` x2 (deploy.replicas): procrastinate's worker (HPINN_JOB_ENGINE): a
#           job's task arrives by LISTEN/NOTIFY, the worker claims that job row and runs it in
#           a spawned child process; a worker silent for HPINN_JOB_STALLED_AFTER_S has its jobs
#           resumed by another. SIGTERM: the children save their state, the jobs are requeued.
# postgres  the database: jobs and procrastinate's tasks, registry AND artifact store
#           (HPINN_ARTIFACTS_URL=db).
#
# HPINN_ARTIFACTS_URL=db: model versions, datasets, job outputs and training state are stored
# in the database (chunked, content-addressed by sha256) and fetched on first use; each
# container's data directory (its own volume: the image declares /var/lib/hpinn a VOLUME) is
# only a local cache. Replicas start one after the other on an advisory lock (migrations, first
# key, default model), so they may start together.
# Set POSTGRES_PASSWORD in the environment or an .env file next to this one for anything but a
# trial run.

name: hpinn

x-hpinn-common: &hpinn-common
  build:
    context: ..
    dockerfile: Dockerfile
  image: hpinn:latest
  restart: unless-stopped
  environment: &hpinn-env
    HPINN_ENV: production
    HPINN_DATABASE_URL: postgresql+psycopg://hpinn:${POSTGRES_PASSWORD:-hpinn}@postgres:5432/hpinn
    HPINN_DATA_DIR: /var/lib/hpinn
    HPINN_ARTIFACTS_URL: db
    HPINN_JOB_EXECUTOR: worker
    HPINN_JOB_ENGINE: procrastinate
    HPINN_LOG_LEVEL: info

x-hpinn-api: &hpinn-api
  <<: *hpinn-common
  command: ["hpinn", "serve"]
  environment:
    <<: *hpinn-env
    HPINN_HOST: 0.0.0.0
  depends_on:
    postgres:
      condition: service_healthy
  healthcheck:
    test:
      - CMD
      - python
      - -c
      - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4)"
    interval: 10s
    timeout: 5s
    start_period: 60s
    retries: 3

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

  api-a:
    <<: *hpinn-api
    volumes:
      - hpinn-cache-a:/var/lib/hpinn

  api-b:
    <<: *hpinn-api
    volumes:
      - hpinn-cache-b:/var/lib/hpinn

  proxy:
    image: nginx:1.27-alpine
    restart: unless-stopped
    ports:
      - "${HPINN_PUBLISH_PORT:-8000}:8000"
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      api-a:
        condition: service_healthy
      api-b:
        condition: service_healthy
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:8000/healthz"]
      interval: 10s
      timeout: 3s
      retries: 3

  worker:
    <<: *hpinn-common
    command: ["hpinn", "worker"]
    deploy:
      replicas: 2
    environment:
      <<: *hpinn-env
      # The api replicas apply the migrations; the workers start once one is healthy.
      HPINN_MIGRATE: "0"
    depends_on:
      postgres:
        condition: service_healthy
      api-a:
        condition: service_healthy
    # time for the children to save their state on SIGTERM (the jobs then resume elsewhere)
    stop_grace_period: 30s
    # A worker serves no HTTP; its liveness is procrastinate's worker heartbeat in the database
    # (procrastinate_workers.last_heartbeat), watched by the other workers.
    healthcheck:
      disable: true

volumes:
  postgres-data:
  hpinn-cache-a:
  hpinn-cache-b:
