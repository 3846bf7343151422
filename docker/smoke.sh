#!/usr/bin/env bash
# Container smoke test: build the production image, run it, use it, stop it.
#
#   bash docker/smoke.sh            (from the repo root, as root; CI runs it the same way)
#
# Without a Docker engine or a reachable registry this uses buildah (vfs storage, chroot
# isolation, host network) and, unless SCANCLEAN_SMOKE_BASE_IMAGE names a base image already
# in the local store, a Debian bookworm base made with debootstrap + Debian's python3 (the
# root filesystem tarball is cached under docker/.cache/, which git ignores).
#
# Steps: install missing tools -> local base -> build image -> inspect its config -> start a
# container on a free loopback port -> wait for /readyz -> docker/smoke_client.py uploads a
# real scan and checks the cleaned PLY and labels -> the server process runs as non-root,
# exec form -> SIGTERM to it while a second upload is in flight -> that upload is answered
# and the container exits with code 0 within SCANCLEAN_SMOKE_STOP_TIMEOUT seconds -> the
# same Dockerfile built with the dask extra runs a scheduler, a worker and the service on them,
# and a scan goes through.
#
# Knobs (environment): SCANCLEAN_SMOKE_BASE_IMAGE (skip the local base), SCANCLEAN_SMOKE_IMAGE
# (tag, default localhost/scanclean:latest), SCANCLEAN_SMOKE_SCAN (PLY to upload),
# SCANCLEAN_SMOKE_READY_TIMEOUT (s, default 120), SCANCLEAN_SMOKE_STOP_TIMEOUT (s, default 20),
# SCANCLEAN_SMOKE_REBUILD_BASE=1 (rebuild the local base from scratch),
# SCANCLEAN_SMOKE_SKIP_BUILD=1 (reuse an image already built under that tag),
# SCANCLEAN_SMOKE_DASK=0 (skip step 9, the dask profile's image on a scheduler and a worker).
set -euo pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.."
ROOT=$PWD
CACHE=$ROOT/docker/.cache
LOGS=$CACHE/logs
IMAGE=${SCANCLEAN_SMOKE_IMAGE:-localhost/scanclean:latest}
DASK_IMAGE=${IMAGE%:*}-dask:latest
LOCAL_BASE=localhost/scanclean-base:bookworm
BASE_TARBALL=$CACHE/base-bookworm-python3.tar
READY_TIMEOUT=${SCANCLEAN_SMOKE_READY_TIMEOUT:-120}
STOP_TIMEOUT=${SCANCLEAN_SMOKE_STOP_TIMEOUT:-20}
CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
B=(buildah --storage-driver vfs)
START=$SECONDS

PASSED=0
DONE=0
CTR=""
RUN_PID=""
SERVER_PID=""
ROOTFS=""
DASK_PIDS=()

mkdir -p "$LOGS"

say() { echo "smoke: $*"; }
ok() {
    PASSED=$((PASSED + 1))
    say "ok - $*"
}
free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }
show_log() { # file [lines]
    if [ -s "$1" ]; then
        echo "----- last ${2:-40} lines of $1"
        tail -n "${2:-40}" "$1"
        echo "-----"
    fi
}
fail() {
    say "FAIL - $*"
    [ -n "$RUN_PID" ] && show_log "$LOGS/server.log" 60
    echo "smoke: $PASSED passed, 1 failed"
    echo "SMOKE FAIL: $* ($((SECONDS - START)) s)"
    DONE=1
    exit 1
}

# the dask step's processes: each `buildah run` leads its own process group (setsid)
stop_dask() {
    local pid
    for pid in "${DASK_PIDS[@]}"; do
        kill -TERM -- "-$pid" 2>/dev/null || true
    done
    for pid in "${DASK_PIDS[@]}"; do
        wait "$pid" 2>/dev/null || true
    done
    DASK_PIDS=()
}

cleanup() {
    local rc=$?
    stop_dask
    if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
        kill -KILL "$SERVER_PID" 2>/dev/null || true
    fi
    if [ -n "$RUN_PID" ] && kill -0 "$RUN_PID" 2>/dev/null; then
        kill -TERM "$RUN_PID" 2>/dev/null || true
        wait "$RUN_PID" 2>/dev/null || true
    fi
    if [ -n "$CTR" ]; then
        "${B[@]}" rm "$CTR" >/dev/null 2>&1 || true
    fi
    if [ -n "$ROOTFS" ] && [ -d "$ROOTFS" ]; then
        rm -rf --one-file-system "$ROOTFS" || true
    fi
    if [ "$DONE" = 0 ] && [ "$rc" != 0 ]; then
        echo "smoke: $PASSED passed, 1 failed"
        echo "SMOKE FAIL: aborted (exit $rc) ($((SECONDS - START)) s)"
    fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ------------------------------------------------------------------ 1. tools
missing=()
command -v buildah >/dev/null || missing+=(buildah)
command -v podman >/dev/null || missing+=(podman)
command -v debootstrap >/dev/null || missing+=(debootstrap)
command -v python3 >/dev/null || missing+=(python3)
python3 -c 'import ensurepip, venv' 2>/dev/null || missing+=(python3-venv)
if [ "${#missing[@]}" -gt 0 ]; then
    [ "$(id -u)" = 0 ] || fail "missing ${missing[*]}: run as root (or install them) first"
    say "installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >"$LOGS/apt.log" 2>&1 || { show_log "$LOGS/apt.log"; fail "apt-get update"; }
    apt-get install -y -qq "${missing[@]}" >>"$LOGS/apt.log" 2>&1 ||
        { show_log "$LOGS/apt.log"; fail "apt-get install ${missing[*]}"; }
fi
[ "$(id -u)" = 0 ] || fail "run as root: buildah with vfs storage and chroot isolation needs it"
ok "tools: $(buildah --version | cut -d' ' -f1-3)"

# client interpreter: the project venv, a system python with the modules, or a private venv
CLIENT_PY=""
for py in "$ROOT/.venv/bin/python" python3 "$CACHE/client-venv/bin/python"; do
    if command -v "$py" >/dev/null && "$py" -c 'import httpx, numpy, plyfile' 2>/dev/null; then
        CLIENT_PY=$py
        break
    fi
done
if [ -z "$CLIENT_PY" ]; then
    say "creating a client venv under docker/.cache (httpx, numpy, plyfile)"
    python3 -m venv "$CACHE/client-venv"
    "$CACHE/client-venv/bin/pip" install -q httpx numpy plyfile >"$LOGS/client-venv.log" 2>&1 ||
        { show_log "$LOGS/client-venv.log"; fail "pip install of the client's modules"; }
    CLIENT_PY=$CACHE/client-venv/bin/python
fi
ok "client python: $CLIENT_PY"

# ------------------------------------------------------------- 2. base image
if [ -n "${SCANCLEAN_SMOKE_BASE_IMAGE:-}" ]; then
    BASE=$SCANCLEAN_SMOKE_BASE_IMAGE
    "${B[@]}" inspect --type image "$BASE" >/dev/null 2>&1 ||
        fail "base image $BASE is not in the local store"
    ok "base image $BASE (given)"
else
    BASE=$LOCAL_BASE
    if [ "${SCANCLEAN_SMOKE_REBUILD_BASE:-0}" = 1 ]; then
        rm -f "$BASE_TARBALL"
        "${B[@]}" rmi "$LOCAL_BASE" >/dev/null 2>&1 || true
    fi
    if "${B[@]}" inspect --type image "$LOCAL_BASE" >/dev/null 2>&1; then
        ok "base image $LOCAL_BASE (already in the local store)"
    else
        if [ ! -s "$BASE_TARBALL" ]; then
            say "debootstrap bookworm + python3, python3-venv (about a minute)"
            ROOTFS=$(mktemp -d "$CACHE/rootfs.XXXXXX")
            chmod 0755 "$ROOTFS" # becomes the image's /: mktemp made it 0700
            t0=$SECONDS
            nice debootstrap --variant=minbase --include=python3,python3-venv \
                bookworm "$ROOTFS" >"$LOGS/debootstrap.log" 2>&1 ||
                { show_log "$LOGS/debootstrap.log"; fail "debootstrap"; }
            chroot "$ROOTFS" apt-get clean
            rm -rf "${ROOTFS:?}"/var/lib/apt/lists/* "$ROOTFS"/var/cache/apt/*.bin \
                "$ROOTFS"/usr/share/doc/* "$ROOTFS"/usr/share/man/* "$ROOTFS"/usr/share/info/* \
                "$ROOTFS"/var/log/apt/* "$ROOTFS"/var/log/*.log \
                "$ROOTFS"/etc/resolv.conf "$ROOTFS"/etc/hostname
            chroot "$ROOTFS" python3 -c 'import ensurepip, venv' ||
                fail "the debootstrapped root has no usable python3 with venv"
            tar --numeric-owner -C "$ROOTFS" -cf "$BASE_TARBALL.tmp" .
            mv "$BASE_TARBALL.tmp" "$BASE_TARBALL"
            rm -rf --one-file-system "$ROOTFS"
            ROOTFS=""
            say "root filesystem cached in ${BASE_TARBALL#"$ROOT"/} ($((SECONDS - t0)) s)"
        fi
        podman --storage-driver vfs import --quiet \
            --change 'ENV LANG=C.UTF-8' --change 'CMD ["/bin/bash"]' \
            "$BASE_TARBALL" "$LOCAL_BASE" >"$LOGS/import.log" 2>&1 ||
            { show_log "$LOGS/import.log"; fail "podman import of the base"; }
        ok "base image $LOCAL_BASE imported from ${BASE_TARBALL#"$ROOT"/}"
    fi
fi

# ------------------------------------------------------------------ 3. build
image_id() { "${B[@]}" images --noheading --no-trunc --format '{{.ID}}' "$1" 2>/dev/null | head -n1; }
old_id=$(image_id "$IMAGE" || true)
build=(--format docker --isolation chroot --network host --build-arg "BASE_IMAGE=$BASE")
if [ -s "$CA_BUNDLE" ]; then
    # the host's CA bundle for pip in the build stage, mounted only while RUN steps run
    build+=(--volume "$CA_BUNDLE:/host-ca.crt:ro" --build-arg PIP_CERT=/host-ca.crt)
fi
if [ "${SCANCLEAN_SMOKE_SKIP_BUILD:-0}" = 1 ] && [ -n "$old_id" ]; then
    ok "image $IMAGE reused (SCANCLEAN_SMOKE_SKIP_BUILD=1)"
else
    say "building $IMAGE from $BASE"
    t0=$SECONDS
    nice "${B[@]}" bud "${build[@]}" -f docker/Dockerfile -t "$IMAGE" . >"$LOGS/build.log" 2>&1 ||
        { show_log "$LOGS/build.log" 60; fail "image build"; }
    new_id=$(image_id "$IMAGE")
    if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ]; then
        "${B[@]}" rmi "$old_id" >/dev/null 2>&1 || true # the previous smoke build, now untagged
    fi
    size=$("${B[@]}" images --format '{{.Size}}' "$IMAGE" | head -n1)
    ok "image built in $((SECONDS - t0)) s ($size)"
fi

# ---------------------------------------------------------- 4. image config
"${B[@]}" inspect --type image "$IMAGE" >"$LOGS/inspect.json"
IMAGE_UID=$(python3 - "$LOGS/inspect.json" <<'EOF'
import json, sys
config = json.load(open(sys.argv[1]))["Docker"]["config"]
problems = []
user = (config.get("User") or "").split(":")[0]
if user in ("", "0", "root"):
    problems.append(f"USER is {config.get('User')!r}: the image would run as root")
cmd = config.get("Cmd") or []
entry = config.get("Entrypoint") or []
argv = entry + cmd
if not argv or argv[0] in ("/bin/sh", "sh", "/bin/bash", "bash"):
    problems.append(f"command {argv!r} is not exec form")
if "scanclean" not in " ".join(argv) or "serve" not in argv:
    problems.append(f"command {argv!r} does not run `scanclean serve`")
test = " ".join((config.get("Healthcheck") or {}).get("Test") or [])
if "/healthz" not in test:
    problems.append("no HEALTHCHECK against /healthz")
if "8000/tcp" not in (config.get("ExposedPorts") or {}):
    problems.append("port 8000 is not exposed")
if "/data" not in (config.get("Volumes") or {}):
    problems.append("/data is not a declared volume")
env = dict(e.split("=", 1) for e in config.get("Env") or [])
if env.get("SCANCLEAN_DATA_DIR") != "/data":
    problems.append("SCANCLEAN_DATA_DIR is not /data")
if any(k.startswith("PIP_") for k in env):
    problems.append("a PIP_* build setting leaked into the image's environment")
if problems:
    sys.exit("; ".join(problems))
uid = user
if not uid.isdigit():
    sys.exit(f"USER {user!r} is not numeric: cannot compare it with the process uid")
print(uid)
EOF
) || fail "image config"
mapfile -t CMD < <(python3 -c '
import json, sys
c = json.load(open(sys.argv[1]))["Docker"]["config"]
print("\n".join((c.get("Entrypoint") or []) + (c.get("Cmd") or [])))' "$LOGS/inspect.json")
ok "image config: USER uid $IMAGE_UID, command ${CMD[*]} (exec form), HEALTHCHECK, EXPOSE 8000, VOLUME /data"

CTR=$("${B[@]}" from --name "scanclean-smoke-$$" "$IMAGE")
run=("${B[@]}" run --isolation chroot --network host)
"${run[@]}" "$CTR" -- test ! -s /host-ca.crt ||
    fail "the build's CA bundle is inside the image (/host-ca.crt is not empty)"
"${run[@]}" "$CTR" -- python -c 'import scanclean.core, scanclean.service' ||
    fail "the image's python cannot import scanclean.core and scanclean.service"
ok "no CA bundle baked in; core and service import in the image"

# ------------------------------------------------------------------ 5. start
PORT=$(free_port)
URL=http://127.0.0.1:$PORT
say "starting the container on $URL"
"${run[@]}" \
    -e SCANCLEAN_HOST=127.0.0.1 -e SCANCLEAN_PORT="$PORT" -e SCANCLEAN_WORKERS=1 \
    "$CTR" -- "${CMD[@]}" >"$LOGS/server.log" 2>&1 &
RUN_PID=$!
t0=$SECONDS
"$CLIENT_PY" docker/smoke_client.py wait --url "$URL" --timeout "$READY_TIMEOUT" --pid "$RUN_PID" ||
    fail "the server did not become ready"
ok "/readyz 200 after $((SECONDS - t0)) s"

# -------------------------------------------------------- 6. server process
# chroot isolation has no PID namespace: the container's processes are host processes,
# descendants of the `buildah run` process. The server is the top-most one running the
# image's command (buildah's own helpers are named buildah-chroot-*).
read -r SERVER_PID SERVER_UID SERVER_PARENT N_PROCS N_ROOT SERVER_ARGS < <(python3 - "$RUN_PID" "${CMD[0]}" <<'EOF'
import os, sys
root, name = int(sys.argv[1]), os.path.basename(sys.argv[2])
procs = {}
for entry in os.listdir("/proc"):
    if not entry.isdigit():
        continue
    try:
        with open(f"/proc/{entry}/stat") as f:
            ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        with open(f"/proc/{entry}/cmdline", "rb") as f:
            argv = [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
        with open(f"/proc/{entry}/status") as f:
            uid = next(int(l.split()[1]) for l in f if l.startswith("Uid:"))
    except (OSError, StopIteration, IndexError, ValueError):
        continue
    procs[int(entry)] = (ppid, uid, argv)
def depth_below_root(pid):
    depth = 0
    while pid in procs and pid != root:
        pid, depth = procs[pid][0], depth + 1
    return depth if pid == root else None
def runs_command(argv):
    return any(os.path.basename(a) == name for a in argv[:2]) and not argv[0].startswith("buildah")
found = sorted((d, pid) for pid, (_, _, argv) in procs.items()
               if runs_command(argv) and (d := depth_below_root(pid)) is not None)
if not found:
    sys.exit(f"no process running {name} under buildah run pid {root}")
pid = found[0][1]
ppid, uid, argv = procs[pid]
parent = procs.get(ppid, (0, 0, ["?"]))[2]
# every process of the container (not buildah's own helpers) must be non-root
inside = [p for p, (_, _, a) in procs.items()
          if a and not os.path.basename(a[0]).startswith("buildah")
          and depth_below_root(p) is not None]
as_root = sum(1 for p in inside if procs[p][1] == 0)
print(pid, uid, os.path.basename(parent[0]) if parent else "?", len(inside), as_root,
      " ".join(argv))
EOF
) || fail "could not find the server process on the host"
[ -n "${SERVER_PID:-}" ] || fail "could not find the server process on the host"
[ "$SERVER_UID" != 0 ] || fail "the server process $SERVER_PID runs as root"
[ "$SERVER_UID" = "$IMAGE_UID" ] ||
    fail "the server process runs as uid $SERVER_UID, not the image's USER $IMAGE_UID"
[ "$N_ROOT" = 0 ] || fail "$N_ROOT of the container's $N_PROCS processes run as root"
case "$SERVER_PARENT" in
    sh | bash | dash) fail "the server was started by a shell ($SERVER_PARENT): not exec form" ;;
esac
ok "server process $SERVER_PID ($SERVER_ARGS) runs as uid $SERVER_UID, started by $SERVER_PARENT; $N_PROCS container process(es), none as root"

# ------------------------------------------------------------------ 7. use it
SCAN=${SCANCLEAN_SMOKE_SCAN:-}
if [ -z "$SCAN" ]; then
    for candidate in ../shared/data/scans/stanford_bunny/raw/bun045.ply core/data/*.ply; do
        if [ -s "$candidate" ]; then
            SCAN=$candidate
            break
        fi
    done
fi
scan_arg=()
[ -n "$SCAN" ] && scan_arg=(--scan "$SCAN")
t0=$SECONDS
"$CLIENT_PY" docker/smoke_client.py check --url "$URL" "${scan_arg[@]}" ||
    fail "denoise round trip"
ok "denoise round trip with ${SCAN:-a synthetic scan} in $((SECONDS - t0)) s"
kill -0 "$SERVER_PID" 2>/dev/null || fail "the server process died during the round trip"

# ------------------------------------------------------------------- 8. stop
# a second upload is in flight when the SIGTERM arrives: it must still be answered
t0=$SECONDS
"$CLIENT_PY" docker/smoke_client.py drain --url "$URL" "${scan_arg[@]}" --pid "$SERVER_PID" \
    --stop-timeout "$STOP_TIMEOUT" ||
    fail "graceful shutdown with a job in flight"
ok "SIGTERM during an upload: the in-flight job was answered, the server stopped"
deadline=$((SECONDS + STOP_TIMEOUT))
while kill -0 "$RUN_PID" 2>/dev/null && [ "$SECONDS" -lt "$deadline" ]; do
    sleep 0.2
done
if kill -0 "$RUN_PID" 2>/dev/null; then
    fail "the container was still running ${STOP_TIMEOUT} s after SIGTERM"
fi
rc=0
wait "$RUN_PID" || rc=$?
RUN_PID=""
SERVER_PID=""
if [ "$rc" != 0 ]; then
    show_log "$LOGS/server.log"
    if grep -q 'subprocess exited on terminated' "$LOGS/server.log"; then
        # buildah's words for a command killed by the signal: the server did not handle it,
        # or (uvicorn >= 0.29) shut down gracefully and then re-raised SIGTERM on itself
        fail "the server died of SIGTERM instead of exiting 0 (buildah run: exit $rc)"
    fi
    fail "the container exited with code $rc after SIGTERM"
fi
ok "container exit code 0 ($((SECONDS - t0)) s for the last upload and the shutdown)"

"${B[@]}" rm "$CTR" >/dev/null
CTR=""

# ------------------------------------------------------- 9. the dask profile
# compose.yaml's "dask" profile: the same Dockerfile with SCANCLEAN_EXTRAS=dask, running a
# scheduler, a worker and the service pointed at them (three processes of one container,
# host network, as the profile's three services), and a real scan through them.
if [ "${SCANCLEAN_SMOKE_DASK:-1}" = 1 ]; then
    if [ "${SCANCLEAN_SMOKE_SKIP_BUILD:-0}" = 1 ] && [ -n "$(image_id "$DASK_IMAGE" || true)" ]; then
        ok "image $DASK_IMAGE reused (SCANCLEAN_SMOKE_SKIP_BUILD=1)"
    else
        say "building $DASK_IMAGE (SCANCLEAN_EXTRAS=dask)"
        t0=$SECONDS
        nice "${B[@]}" bud "${build[@]}" --build-arg SCANCLEAN_EXTRAS=dask \
            -f docker/Dockerfile -t "$DASK_IMAGE" . >"$LOGS/build-dask.log" 2>&1 ||
            { show_log "$LOGS/build-dask.log" 60; fail "dask image build"; }
        ok "dask image built in $((SECONDS - t0)) s"
    fi
    CTR=$("${B[@]}" from --name "scanclean-smoke-dask-$$" "$DASK_IMAGE")
    SCHED_PORT=$(free_port)
    PORT=$(free_port)
    URL=http://127.0.0.1:$PORT
    setsid "${run[@]}" "$CTR" -- dask scheduler --host 127.0.0.1 --port "$SCHED_PORT" \
        --no-dashboard >"$LOGS/dask-scheduler.log" 2>&1 &
    DASK_PIDS+=($!)
    setsid "${run[@]}" "$CTR" -- dask worker "tcp://127.0.0.1:$SCHED_PORT" --nthreads 1 \
        --no-dashboard >"$LOGS/dask-worker.log" 2>&1 &
    DASK_PIDS+=($!)
    setsid "${run[@]}" -e SCANCLEAN_HOST=127.0.0.1 -e SCANCLEAN_PORT="$PORT" \
        -e SCANCLEAN_DASK_SCHEDULER="tcp://127.0.0.1:$SCHED_PORT" \
        "$CTR" -- "${CMD[@]}" >"$LOGS/server-dask.log" 2>&1 &
    DASK_PIDS+=($!)
    t0=$SECONDS
    # /readyz is 200 only once the scheduler answers and has a worker
    "$CLIENT_PY" docker/smoke_client.py wait --url "$URL" --timeout "$READY_TIMEOUT" \
        --pid "${DASK_PIDS[2]}" ||
        { show_log "$LOGS/dask-scheduler.log"; show_log "$LOGS/dask-worker.log";
          show_log "$LOGS/server-dask.log"; fail "the service on Dask did not become ready"; }
    ok "scheduler, worker and service up, /readyz 200 after $((SECONDS - t0)) s"
    t0=$SECONDS
    "$CLIENT_PY" docker/smoke_client.py check --url "$URL" "${scan_arg[@]}" ||
        { show_log "$LOGS/dask-worker.log"; show_log "$LOGS/server-dask.log";
          fail "denoise round trip on Dask"; }
    # the job counted by the Dask back end's own metric, not by the local pool's
    "$CLIENT_PY" -c 'import sys, httpx; t = httpx.get(sys.argv[1] + "/metrics").text
sys.exit(0 if "scanclean_dask_jobs_total{outcome=\"succeeded\"} 1.0" in t
         else "no succeeded Dask job in /metrics: " + repr([l for l in t.splitlines() if "dask" in l]))' "$URL" ||
        fail "the job did not run on Dask"
    ok "denoise round trip through the Dask worker in $((SECONDS - t0)) s"
    stop_dask
    "${B[@]}" rm "$CTR" >/dev/null
    CTR=""
fi

DONE=1
echo "smoke: $PASSED passed, 0 failed"
echo "SMOKE PASS ($((SECONDS - START)) s; logs in docker/.cache/logs)"
