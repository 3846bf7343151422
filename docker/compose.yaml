# scanclean as one container: `docker compose -f docker/compose.yaml up -d --build`
#
# Every setting is an environment variable; the values below are the defaults an operator
# changes in a `.env` file next to this one (or exported in the shell), e.g.
#   SCANCLEAN_API_KEYS=key-for-station-1,key-for-station-2
#   SCANCLEAN_MEMORY=8g
#
# Memory: each worker's job is estimated before it runs and refused above
# SCANCLEAN_WORKER_MEMORY_BYTES (413 over-memory-budget); each worker is also capped there
# (RLIMIT_AS above its start-up size: an overrun fails the job as out-of-memory, never the
# container). Size the container at workers x (budget + 300 MiB) + 300 MiB:
#   2 x (2.5 GiB + 0.3) + 0.3 = 5.9 GiB  ->  memory: 6g (the defaults below)
# and keep SCANCLEAN_MAX_POINTS at what one budget takes with default params (about
# 2,250 bytes per point: 1,000,000 points ~ 2.2 GiB). More workers: raise memory with them.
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
      # denoising worker processes (one job each, one BLAS thread each): <= the cpus limit
      SCANCLEAN_WORKERS: ${SCANCLEAN_WORKERS:-2}
      # jobs that may wait for a worker; beyond it new jobs get 503 + Retry-After
      SCANCLEAN_QUEUE_SIZE: ${SCANCLEAN_QUEUE_SIZE:-16}
      # request bodies larger than this get 413
      SCANCLEAN_MAX_UPLOAD_BYTES: ${SCANCLEAN_MAX_UPLOAD_BYTES:-268435456}
      # scans declaring more vertices than this are refused (fits one worker's budget)
      SCANCLEAN_MAX_POINTS: ${SCANCLEAN_MAX_POINTS:-1000000}
      # memory budget of one worker's job, bytes (see the sizing rule at the top)
      SCANCLEAN_WORKER_MEMORY_BYTES: ${SCANCLEAN_WORKER_MEMORY_BYTES:-2684354560}
      # a job running longer than this is killed and fails
      SCANCLEAN_JOB_TIMEOUT_S: ${SCANCLEAN_JOB_TIMEOUT_S:-600}
      # finished jobs and their files are deleted this long after they end
      SCANCLEAN_JOB_TTL_S: ${SCANCLEAN_JOB_TTL_S:-86400}
      # /readyz fails (503) and uploads are refused (507) below this much free space
      SCANCLEAN_MIN_FREE_BYTES: ${SCANCLEAN_MIN_FREE_BYTES:-268435456}
      # open client connections at most (lowered below the open-file limit); idle ones are
      # evicted first. A request head must arrive within HEADER_TIMEOUT_S, a body may pause
      # at most BODY_TIMEOUT_S and bring MIN_BODY_BYTES_PER_S over each last BODY_TIMEOUT_S,
      # an idle keep-alive connection lives KEEP_ALIVE_TIMEOUT_S
      SCANCLEAN_MAX_CONNECTIONS: ${SCANCLEAN_MAX_CONNECTIONS:-256}
      SCANCLEAN_HEADER_TIMEOUT_S: ${SCANCLEAN_HEADER_TIMEOUT_S:-10}
      SCANCLEAN_BODY_TIMEOUT_S: ${SCANCLEAN_BODY_TIMEOUT_S:-30}
      SCANCLEAN_MIN_BODY_BYTES_PER_S: ${SCANCLEAN_MIN_BODY_BYTES_PER_S:-8192}
      SCANCLEAN_KEEP_ALIVE_TIMEOUT_S: ${SCANCLEAN_KEEP_ALIVE_TIMEOUT_S:-5}
      # comma-separated bearer keys (Authorization: Bearer KEY); empty = open service
      SCANCLEAN_API_KEYS: ${SCANCLEAN_API_KEYS:-}
      # on SIGTERM: stop admitting, give running jobs this long, then stop and re-queue them;
      # the process exits within this + 5 s (< stop_grace_period)
      SCANCLEAN_SHUTDOWN_GRACE_S: ${SCANCLEAN_SHUTDOWN_GRACE_S:-30}
      # debug | info | warning | error (JSON-lines log on stderr)
      SCANCLEAN_LOG_LEVEL: ${SCANCLEAN_LOG_LEVEL:-info}
    deploy:
      resources:
        limits:
          cpus: "${SCANCLEAN_CPUS:-2}"
          memory: ${SCANCLEAN_MEMORY:-6g}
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
    # SIGTERM first; SIGKILL only after this (> SCANCLEAN_SHUTDOWN_GRACE_S + 5 s)
    stop_signal: SIGTERM
    stop_grace_period: 45s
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


  # ---- profile "dask": the service on a Dask cluster (README, "Dask deployment") -----------
  # `docker compose -f docker/compose.yaml --profile dask up -d --build` adds a scheduler,
  # two workers and a second service (port 8001) whose jobs run on them. No volume is shared:
  # scans and results travel through Dask. The image is scanclean's with the 'dask' extra,
  # built from the same Dockerfile (every service that uses it says how, so it never depends
  # on another service's build finishing first, nor on a registry).
  dask-scheduler:
    profiles: [dask]
    image: scanclean-dask:latest
    build: &dask-build
      context: ..
      dockerfile: docker/Dockerfile
      args:
        BASE_IMAGE: ${SCANCLEAN_BASE_IMAGE:-python:3.11-slim}
        SCANCLEAN_EXTRAS: dask
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    restart: unless-stopped
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]

  dask-worker-1: &dask-worker
    profiles: [dask]
    image: scanclean-dask:latest
    build: *dask-build
    depends_on: [dask-scheduler]
    # one thread per worker process: the kernels are single-threaded per job (BLAS pinned)
    command: ["dask", "worker", "tcp://dask-scheduler:8786", "--nthreads", "1",
              "--memory-limit", "${SCANCLEAN_DASK_WORKER_MEMORY:-4GiB}", "--no-dashboard"]
    environment:
      OMP_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      NUMBA_NUM_THREADS: 1
    deploy:
      resources:
        limits:
          cpus: "1"
          memory: ${SCANCLEAN_DASK_WORKER_MEMORY_LIMIT:-5g}
    restart: unless-stopped
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]

  dask-worker-2: *dask-worker

  scanclean-dask:
    profiles: [dask]
    image: scanclean-dask:latest
    build: *dask-build
    depends_on: [dask-scheduler]
    ports:
      - "${SCANCLEAN_DASK_PUBLISH:-8001}:8000"
    volumes:
      - /data  # its own (anonymous) volume: the Dask workers never see it
    environment:
      SCANCLEAN_HOST: 0.0.0.0
      SCANCLEAN_PORT: 8000
      SCANCLEAN_DATA_DIR: /data
      SCANCLEAN_DASK_SCHEDULER: tcp://dask-scheduler:8786
      # a job estimated above this on one Dask worker is processed in tiles over the cluster
      SCANCLEAN_MEMORY_BUDGET_BYTES: ${SCANCLEAN_MEMORY_BUDGET_BYTES:-3221225472}
      SCANCLEAN_MAX_POINTS: ${SCANCLEAN_DASK_MAX_POINTS:-50000000}
      SCANCLEAN_MAX_UPLOAD_BYTES: ${SCANCLEAN_DASK_MAX_UPLOAD_BYTES:-1073741824}
      SCANCLEAN_JOB_TIMEOUT_S: ${SCANCLEAN_JOB_TIMEOUT_S:-600}
      SCANCLEAN_API_KEYS: ${SCANCLEAN_API_KEYS:-}
      SCANCLEAN_LOG_LEVEL: ${SCANCLEAN_LOG_LEVEL:-info}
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
    stop_grace_period: 45s
    restart: unless-stopped
    cap_drop: [ALL]
    security_opt: [no-new-privileges:true]

volumes:
  scanclean-data:
