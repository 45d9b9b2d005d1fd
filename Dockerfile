# syntax=docker/dockerfile:1
# hpinn service image: the API (`hpinn serve`) and the training worker (`hpinn worker`) share it.
#
#   docker build -t hpinn .
#   docker compose -f docker/compose.yaml up
#
# Two stages: `build` installs CPU-only torch (pinned, from the PyTorch CPU index, so that no
# CUDA build is pulled) and the project into a virtualenv; the runtime stage copies only that
# virtualenv plus the migrations, runs as a non-root user and carries no compiler, no test or
# dev dependencies.

ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first and pinned: the project's own `torch==2.13.0` requirement is then already met by
# the CPU wheel (2.13.0+cpu), and pip never fetches the multi-gigabyte CUDA variant.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0
WORKDIR /src
COPY pyproject.toml README.md ./
COPY hpinn ./hpinn
COPY app ./app
# A regular (non-editable) install of the runtime dependencies only: no [test] / [dev] extras.
RUN pip install . && pip check

FROM ${PYTHON_IMAGE} AS runtime
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    HPINN_ENV=production \
    HPINN_HOST=0.0.0.0 \
    HPINN_PORT=8000 \
    HPINN_DATA_DIR=/var/lib/hpinn \
    HPINN_MIGRATIONS_DIR=/opt/hpinn/migrations
RUN groupadd --system --gid 10001 hpinn \
    && useradd --system --uid 10001 --gid hpinn --home-dir /var/lib/hpinn --shell /usr/sbin/nologin hpinn \
    && mkdir -p /var/lib/hpinn \
    && chown hpinn:hpinn /var/lib/hpinn
COPY --from=build /opt/venv /opt/venv
# The package is installed into site-packages, so the migrations travel beside it in /opt/hpinn
# and HPINN_MIGRATIONS_DIR points `hpinn db upgrade` (and the API's start-up) at them;
# alembic.ini keeps the plain `alembic` command usable from /opt/hpinn.
WORKDIR /opt/hpinn
COPY alembic.ini ./
COPY migrations ./migrations
COPY docker/entrypoint.sh ./docker/
RUN chmod 0755 docker/entrypoint.sh
USER hpinn:hpinn
VOLUME ["/var/lib/hpinn"]
EXPOSE 8000
# /healthz answers while the process is alive (readiness is /readyz). python:3.11-slim has no
# curl, so the probe is a one-line urllib call.
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('HPINN_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["/opt/hpinn/docker/entrypoint.sh"]
CMD ["hpinn", "serve"]
