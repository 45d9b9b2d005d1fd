#!/bin/sh
# Container entry point of the hpinn image (api and worker services).
#
# 1. wait until the database named by HPINN_DATABASE_URL answers (`hpinn db wait`,
#    SQLAlchemy, up to HPINN_DB_WAIT_TIMEOUT seconds, default 60);
# 2. apply the Alembic migrations with `hpinn db upgrade`, unless HPINN_MIGRATE=0 (the compose
#    worker sets it: only the api migrates, and the worker starts after the api is healthy);
# 3. exec the command (default `hpinn serve`), so that it runs as PID 1 and gets the signals.
set -eu

if [ -n "${HPINN_DATABASE_URL:-}" ]; then
    hpinn db wait --timeout "${HPINN_DB_WAIT_TIMEOUT:-60}"
else
    echo "entrypoint: HPINN_DATABASE_URL not set; the service uses its embedded SQLite default" >&2
fi

if [ "${HPINN_MIGRATE:-1}" != "0" ]; then
    echo "entrypoint: hpinn db upgrade" >&2
    hpinn db upgrade
fi

if [ "$#" -eq 0 ]; then
    set -- hpinn serve
fi
exec "$@"
