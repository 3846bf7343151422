# scanclean as one container: `docker compose -f docker/compose.yaml up -d --build`
#
# Every setting is an environment variable; the values below are the defaults an operator
# changes in a `.env` file next to this one (or exported in the shell), e.g.
#   SCANCLEAN_API_KEYS=key-for-station-1,key-for-station-2
#   SCANCLEAN_MEMORY=8g
name: scanclean

services:
  scanclean:
    image: scanclean:latest
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${SCANCLEAN_BASE_IMAGE:-python:3.11-slim}
    # the image's CMD (`scanclean serve`, exec form) is the server, PID 1
    ports:
      - "${SCANCLEAN_PUBLISH:-8000}:8000"
    volumes:
      - scanclean-data:/data
    environment:
      SCANCLEAN_HOST: 0.0.0.0
      SCANCLEAN_PORT: 8000
      SCANCLEAN_DATA_DIR: /data
      # denoising worker processes (one BLAS thread each); keep <= the cpus limit
      SCANCLEAN_WORKERS: ${SCANCLEAN_WORKERS:-2}
      # jobs waiting for a worker before POSTs get 503 + Retry-After
      SCANCLEAN_MAX_QUEUE: ${SCANCLEAN_MAX_QUEUE:-16}
      # uploads larger than this get 413
      SCANCLEAN_MAX_UPLOAD_BYTES: ${SCANCLEAN_MAX_UPLOAD_BYTES:-268435456}
      # a job running longer than this fails (its worker is stopped)
      SCANCLEAN_JOB_TIMEOUT_S: ${SCANCLEAN_JOB_TIMEOUT_S:-600}
      # finished jobs and their files are removed after this
      SCANCLEAN_JOB_TTL_S: ${SCANCLEAN_JOB_TTL_S:-86400}
      # comma-separated bearer tokens; empty = no authentication
      SCANCLEAN_API_KEYS: ${SCANCLEAN_API_KEYS:-}
      # on SIGTERM: stop admitting, let running jobs finish for up to this long
      SCANCLEAN_SHUTDOWN_GRACE_S: ${SCANCLEAN_SHUTDOWN_GRACE_S:-25}
      # Dask scheduler address (tcp://host:8786) to scale out; empty = local process pool
      SCANCLEAN_EXECUTOR_ADDRESS: ${SCANCLEAN_EXECUTOR_ADDRESS:-}
      SCANCLEAN_LOG_LEVEL: ${SCANCLEAN_LOG_LEVEL:-info}
    deploy:
      resources:
        limits:
          cpus: "${SCANCLEAN_CPUS:-2}"
          memory: ${SCANCLEAN_MEMORY:-4g}
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
      interval: 30s
      timeout: 5s
      start_period: 20s
      retries: 3
    # SIGTERM first; SIGKILL only after this (longer than SCANCLEAN_SHUTDOWN_GRACE_S)
    stop_signal: SIGTERM
    stop_grace_period: 30s
    restart: unless-stopped
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: "3"

volumes:
  scanclean-data:
