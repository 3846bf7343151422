# scanclean production image.
#
#   docker build -f docker/Dockerfile -t scanclean .
#   docker run --rm -p 8000:8000 -v scanclean-data:/data scanclean
#
# BASE_IMAGE must provide Debian-style `python3` (3.11+) with the venv module:
# the official python:3.11-slim image, or a local Debian bookworm base with
# python3 + python3-venv installed (docker/smoke.sh builds one).
#
# SCANCLEAN_EXTRAS names optional extras to install, e.g. `--build-arg SCANCLEAN_EXTRAS=dask`
# for the image of compose.yaml's "dask" profile (scheduler, workers and the service on them).
ARG BASE_IMAGE=python:3.11-slim
ARG SCANCLEAN_EXTRAS=

# ---------------------------------------------------------------- build stage
FROM ${BASE_IMAGE} AS build
# Path of a CA bundle mounted into the build (never copied into an image), for
# networks whose TLS goes through their own certificate authority. Empty: the
# base image's default trust store.
ARG PIP_CERT=
ARG SCANCLEAN_EXTRAS
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
RUN python3 -m venv /opt/build-venv
COPY . /src
# The project wheel, then every dependency as a wheel, so the runtime stage
# installs offline from /wheels.
RUN set -eu; \
    if [ -n "${PIP_CERT}" ]; then export PIP_CERT; else unset PIP_CERT; fi; \
    /opt/build-venv/bin/pip wheel --no-deps --wheel-dir /wheels . ; \
    wheel=$(ls /wheels/scanclean-*.whl); \
    /opt/build-venv/bin/pip wheel --wheel-dir /wheels "${wheel}${SCANCLEAN_EXTRAS:+[${SCANCLEAN_EXTRAS}]}"

# -------------------------------------------------------------- runtime stage
FROM ${BASE_IMAGE} AS runtime
ARG SCANCLEAN_EXTRAS
ENV PATH=/opt/venv/bin:${PATH} \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    # one BLAS/OpenMP thread per worker process: parallelism comes from workers
    OMP_NUM_THREADS=1 \
    OPENBLAS_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    NUMEXPR_NUM_THREADS=1 \
    NUMBA_NUM_THREADS=1 \
    # numba's compiled-kernel cache: warmed below, writable by the service user
    NUMBA_CACHE_DIR=/var/cache/scanclean/numba \
    # service settings (all overridable at run time with -e / environment:)
    SCANCLEAN_HOST=0.0.0.0 \
    SCANCLEAN_PORT=8000 \
    SCANCLEAN_DATA_DIR=/data

RUN groupadd --gid 10001 scanclean \
 && useradd --no-log-init --uid 10001 --gid scanclean --home-dir /data --no-create-home \
        --shell /usr/sbin/nologin scanclean \
 && mkdir -p /data /var/cache/scanclean/numba \
 && chown -R scanclean:scanclean /data /var/cache/scanclean

# the wheels are bind-mounted from the build stage: they never land in a layer
RUN --mount=type=bind,from=build,source=/wheels,target=/tmp/wheels \
    set -eu; \
    python3 -m venv /opt/venv; \
    /opt/venv/bin/pip install --no-index --no-cache-dir --disable-pip-version-check \
        --find-links /tmp/wheels "scanclean${SCANCLEAN_EXTRAS:+[${SCANCLEAN_EXTRAS}]}"; \
    /opt/venv/bin/pip uninstall -y --disable-pip-version-check pip setuptools; \
    /opt/venv/bin/python -c "import scanclean.core, scanclean.service"

USER 10001:10001
# Denoise the bundled example as the service user, once with each trilateral order (the
# default picks one per cloud): proves the installed CLI works and compiles the numba
# kernels into NUMBA_CACHE_DIR, so the first request does not pay for the compilation
# (54 s on 2 cores, measured 2026-12-22; see the README).
RUN cd /tmp \
 && echo '{"small_scale": {"trilateral_order": 2}}' > /tmp/order-2.json \
 && scanclean denoise --example -o /tmp/warm-up.ply --quiet \
 && scanclean denoise --example --params /tmp/order-2.json -o /tmp/warm-up.ply --quiet \
 && rm -f /tmp/warm-up.ply /tmp/order-2.json

WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('SCANCLEAN_PORT', '8000'), timeout=4)" || exit 1

STOPSIGNAL SIGTERM
# exec form: the server is PID 1 and receives SIGTERM itself (graceful shutdown)
CMD ["scanclean", "serve"]
