"""HTTP side of the container smoke test (run on the host by docker/smoke.sh).

    python docker/smoke_client.py wait --url http://127.0.0.1:PORT [--timeout 120] [--pid PID]
    python docker/smoke_client.py check --url http://127.0.0.1:PORT --scan SCAN.ply
    python docker/smoke_client.py drain --url http://127.0.0.1:PORT --scan SCAN.ply --pid PID

`wait` polls GET /readyz until it answers 200 (fails early if --pid dies).
`check` probes /healthz and /readyz, uploads the scan to POST /v1/denoise, parses the
cleaned PLY, fetches GET /v1/jobs/{id}/labels and checks that the two agree with the input.
`drain` starts the same upload, waits until /readyz reports the job running, sends SIGTERM
to the server process --pid and checks that the in-flight request still gets its cleaned PLY
(graceful shutdown lets running jobs finish).
Each failed check prints `FAIL: ...` and exits 1. Needs httpx, numpy and plyfile.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from plyfile import PlyData, PlyElement

KEPT, OUTLIER, INVALID = 0, 1, 2
VALID_LABELS = {KEPT, OUTLIER, INVALID}
LABEL_NAMES = {KEPT: "kept", OUTLIER: "outlier", INVALID: "invalid"}
#: where POST /v1/denoise names its job (the first one present is used)
JOB_ID_HEADERS = ("X-Job-Id", "Scanclean-Job-Id")


class SmokeError(Exception):
    """A smoke check that did not hold."""


def require(condition: bool, message: str) -> None:
    if not condition:
        raise SmokeError(message)


def log(message: str) -> None:
    print(f"smoke_client: {message}", flush=True)


def wait_ready(url: str, timeout: float, pid: int | None) -> None:
    deadline = time.monotonic() + timeout
    last = "no answer yet"
    with httpx.Client(base_url=url, timeout=5.0) as client:
        while time.monotonic() < deadline:
            if pid is not None and not _alive(pid):
                raise SmokeError(f"server process {pid} exited before /readyz answered 200")
            try:
                response = client.get("/readyz")
                if response.status_code == 200:
                    log(f"/readyz 200 after {timeout - (deadline - time.monotonic()):.1f} s")
                    return
                last = f"HTTP {response.status_code}: {response.text[:200]}"
            except httpx.TransportError as exc:
                last = f"{type(exc).__name__}: {exc}"
            time.sleep(0.5)
    raise SmokeError(f"/readyz not 200 within {timeout:.0f} s (last: {last})")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def synthetic_scan() -> bytes:
    """A noisy sphere with a few far outliers, as binary PLY (used when no scan is on disk)."""
    rng = np.random.default_rng(0)
    n = 4000
    directions = rng.normal(size=(n, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points = directions * (1.0 + rng.normal(scale=0.005, size=(n, 1)))
    points[:40] = rng.uniform(-3.0, 3.0, size=(40, 3))
    vertex = np.empty(n, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = points.T.astype("f4")
    buffer = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex")]).write(buffer)
    return buffer.getvalue()


def read_ply(data: bytes, what: str) -> PlyData:
    try:
        with warnings.catch_warnings():
            # plyfile warns on the empty list rows of a range_grid: harmless here
            warnings.simplefilter("ignore", UserWarning)
            return PlyData.read(io.BytesIO(data))
    except Exception as exc:
        raise SmokeError(f"{what} does not parse as PLY: {type(exc).__name__}: {exc}") from exc


def vertex_count(ply: PlyData) -> int:
    names = [element.name for element in ply.elements]
    require("vertex" in names, f"no vertex element (elements: {names})")
    return int(ply["vertex"].count)


def parse_counts(header: str) -> dict[str, int]:
    """`kept=1;outlier=2` -> {"kept": 1, "outlier": 2} (unparsable parts are skipped)."""
    counts = {}
    for part in header.split(";"):
        name, _, value = part.strip().partition("=")
        if name and value.strip().isdigit():
            counts[name] = int(value)
    return counts


def load_scan(scan: Path | None) -> tuple[bytes, str]:
    if scan is not None:
        return scan.read_bytes(), scan.name
    log("no scan file given: uploading a synthetic noisy sphere")
    return synthetic_scan(), "synthetic_sphere.ply"


def drain(url: str, scan: Path | None, pid: int, timeout: float, stop_timeout: float) -> None:
    payload, name = load_scan(scan)
    outcome: dict[str, Any] = {}

    def post() -> None:
        with httpx.Client(base_url=url, timeout=httpx.Timeout(timeout, connect=10.0)) as client:
            try:
                outcome["response"] = client.post(
                    "/v1/denoise", files={"scan": (name, payload, "application/octet-stream")}
                )
            except httpx.HTTPError as exc:
                outcome["error"] = exc

    worker = threading.Thread(target=post, daemon=True)
    worker.start()
    running = False
    deadline = time.monotonic() + 30.0
    with httpx.Client(base_url=url, timeout=5.0) as probe:
        while worker.is_alive() and time.monotonic() < deadline:
            try:
                body = probe.get("/readyz").json()
            except (httpx.HTTPError, ValueError):
                body = {}
            if not isinstance(body, dict) or "running" not in body:
                time.sleep(1.0)  # no job counter to watch: give the upload a moment
                break
            if int(body["running"]) >= 1:
                running = True
                break
            time.sleep(0.05)
    if not worker.is_alive():
        log("note: the job finished before SIGTERM; the in-flight case was not exercised")
    log(f"SIGTERM to server process {pid} ({'job running' if running else 'job in flight'})")
    os.kill(pid, signal.SIGTERM)
    sent = time.monotonic()
    worker.join(timeout)
    require(not worker.is_alive(), f"in-flight POST /v1/denoise unanswered after {timeout} s")
    if "error" in outcome:
        exc = outcome["error"]
        raise SmokeError(f"in-flight POST /v1/denoise lost on SIGTERM: {type(exc).__name__}: {exc}")
    response = outcome["response"]
    require(
        response.status_code == 200,
        f"in-flight POST /v1/denoise -> {response.status_code} {response.text[:500]}",
    )
    answered = time.monotonic() - sent
    while _alive(pid) and time.monotonic() - sent < stop_timeout:
        time.sleep(0.05)
    stopped = time.monotonic() - sent
    require(not _alive(pid), f"server process {pid} still alive {stop_timeout:.0f} s after SIGTERM")
    log(
        f"after SIGTERM: in-flight job answered in {answered:.1f} s, server gone in {stopped:.1f} s"
    )
    n_out = vertex_count(read_ply(response.content, "cleaned PLY of the in-flight job"))
    require(n_out > 0, "cleaned PLY of the in-flight job has 0 vertices")
    log(f"in-flight job's cleaned PLY has {n_out} vertices")


def check(url: str, scan: Path | None, params: str | None, timeout: float) -> dict[str, Any]:
    payload, name = load_scan(scan)
    n_in = vertex_count(read_ply(payload, f"input {name}"))
    log(f"input {name}: {len(payload)} bytes, {n_in} vertices")

    with httpx.Client(base_url=url, timeout=httpx.Timeout(timeout, connect=10.0)) as client:
        health = client.get("/healthz")
        require(health.status_code == 200, f"GET /healthz -> {health.status_code} {health.text}")
        try:
            health.json()
        except ValueError as exc:
            raise SmokeError(f"GET /healthz body is not JSON: {health.text[:200]!r}") from exc
        ready = client.get("/readyz")
        require(ready.status_code == 200, f"GET /readyz -> {ready.status_code} {ready.text}")

        data = {"params": params} if params is not None else None
        started = time.monotonic()
        response = client.post(
            "/v1/denoise",
            files={"scan": (name, payload, "application/octet-stream")},
            data=data,
        )
        elapsed = time.monotonic() - started
        require(
            response.status_code == 200,
            f"POST /v1/denoise -> {response.status_code} {response.text[:1000]}",
        )
        job_id = next((response.headers[h] for h in JOB_ID_HEADERS if h in response.headers), "")
        require(
            bool(job_id),
            f"POST /v1/denoise: no job id header {JOB_ID_HEADERS} ({dict(response.headers)})",
        )
        log(f"POST /v1/denoise 200 in {elapsed:.1f} s, job {job_id}, {len(response.content)} B")

        cleaned = read_ply(response.content, "cleaned PLY")
        n_out = vertex_count(cleaned)
        require(n_out > 0, "cleaned PLY has 0 vertices")
        require(n_out <= n_in, f"cleaned PLY has {n_out} vertices, more than the {n_in} sent")
        properties = [p.name for p in cleaned["vertex"].properties]
        for axis in ("x", "y", "z"):
            require(axis in properties, f"cleaned PLY lacks vertex property {axis!r}")

        labels_response = client.get(f"/v1/jobs/{job_id}/labels")
        require(
            labels_response.status_code == 200,
            f"GET /v1/jobs/{job_id}/labels -> {labels_response.status_code} "
            f"{labels_response.text[:500]}",
        )
        try:
            body = labels_response.json()
        except ValueError as exc:
            raise SmokeError(f"labels body is not JSON: {labels_response.text[:200]!r}") from exc
        require(isinstance(body, dict) and "labels" in body, f"labels body: {str(body)[:200]}")
        labels = np.asarray(body["labels"])
        require(labels.ndim == 1, f"labels is not a flat list (shape {labels.shape})")
        require(
            labels.size == n_in,
            f"{labels.size} labels for {n_in} input vertices",
        )
        unknown = set(np.unique(labels).tolist()) - VALID_LABELS
        require(not unknown, f"unknown label values {sorted(unknown)}")
        values, value_counts = np.unique(labels, return_counts=True)
        counts = {int(v): int(c) for v, c in zip(values, value_counts, strict=True)}
        n_kept = counts.get(KEPT, 0)

        if n_out == n_in and n_kept != n_in:
            # every point returned (output.removed="keep"): the PLY's label marks removals
            require("scalar_label" in properties, "all points returned but no label property")
            ply_labels = np.asarray(cleaned["vertex"]["scalar_label"])
            require(
                np.array_equal(ply_labels, labels),
                "label property of the returned PLY differs from the labels endpoint",
            )
        else:
            require(
                n_out == n_kept,
                f"cleaned PLY has {n_out} vertices but the labels endpoint keeps {n_kept}",
            )
            if "scalar_label" in properties:
                ply_labels = np.asarray(cleaned["vertex"]["scalar_label"])
                require(bool(np.all(ply_labels == KEPT)), "a dropped point is in the cleaned PLY")
        if "scalar_source_index" in properties:
            source = np.asarray(cleaned["vertex"]["scalar_source_index"]).astype(np.int64)
            require(bool(np.all((source >= 0) & (source < n_in))), "source_index out of range")
            require(np.unique(source).size == source.size, "source_index has duplicates")
            if n_out != n_in:
                require(
                    bool(np.all(labels[source] == KEPT)),
                    "source_index points at vertices the labels endpoint did not keep",
                )

        header_counts = parse_counts(response.headers.get("Scanclean-Counts", ""))
        for value, label_name in LABEL_NAMES.items():
            if label_name in header_counts:
                require(
                    header_counts[label_name] == counts.get(value, 0),
                    f"Scanclean-Counts says {label_name}={header_counts[label_name]}, "
                    f"the labels endpoint has {counts.get(value, 0)}",
                )

        metrics = client.get("/metrics")
        if metrics.status_code != 200:
            log(f"note: GET /metrics -> {metrics.status_code} (not checked)")

    summary = {
        "job_id": job_id,
        "input_vertices": n_in,
        "output_vertices": n_out,
        "label_counts": {name: counts.get(value, 0) for value, name in LABEL_NAMES.items()},
        "denoise_seconds": round(elapsed, 2),
    }
    log("summary " + json.dumps(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    wait_parser = sub.add_parser("wait", help="wait until GET /readyz answers 200")
    wait_parser.add_argument("--url", required=True)
    wait_parser.add_argument("--timeout", type=float, default=120.0)
    wait_parser.add_argument("--pid", type=int, help="fail early if this process dies")
    check_parser = sub.add_parser("check", help="upload a scan and check the results")
    check_parser.add_argument("--url", required=True)
    check_parser.add_argument("--scan", type=Path, help="PLY to upload (default: synthetic)")
    check_parser.add_argument("--params", help="JSON string sent as the params field")
    check_parser.add_argument("--timeout", type=float, default=300.0, help="per request, s")
    drain_parser = sub.add_parser("drain", help="SIGTERM the server during an upload")
    drain_parser.add_argument("--url", required=True)
    drain_parser.add_argument("--scan", type=Path, help="PLY to upload (default: synthetic)")
    drain_parser.add_argument("--pid", type=int, required=True, help="server process to stop")
    drain_parser.add_argument("--timeout", type=float, default=60.0, help="for the answer, s")
    drain_parser.add_argument(
        "--stop-timeout", type=float, default=20.0, help="SIGTERM to process gone, s"
    )
    args = parser.parse_args(argv)
    try:
        if args.command == "wait":
            wait_ready(args.url, args.timeout, args.pid)
        elif args.command == "drain":
            drain(args.url, args.scan, args.pid, args.timeout, args.stop_timeout)
        else:
            check(args.url, args.scan, args.params, args.timeout)
    except SmokeError as exc:
        print(f"smoke_client: FAIL: {exc}", file=sys.stderr, flush=True)
        return 1
    except httpx.HTTPError as exc:
        print(f"smoke_client: FAIL: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
