"""Regression tests of issue 7 (service hardening), each against a real ``scanclean serve``:
full disk, damaged state files, memory limits, orphaned workers and clean shutdown.

The hostile-input defects (header bypass, long details, metric labels, non-finite params,
extreme coordinates, downloads racing DELETE, connection limits) are in
``test_hostile.py``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from _svc import SCANS, make_ply
from test_server import MODULE, Server, files, pid_alive, poll, start_server, stop_server

from scanclean.service import jobfiles, worker
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.jobs import new_job_id

pytestmark = pytest.mark.slow

BUNNY = SCANS / "bun045.ply"


def problem_of(r: httpx.Response, status: int, slug: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body: dict[str, Any] = r.json()
    assert body["type"] == f"/problems/{slug}"
    return body


def wait_for(predicate: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.05)


def wait_status(client: httpx.Client, job_id: str, status: str, timeout: float = 60) -> None:
    wait_for(
        lambda: client.get(f"/v1/jobs/{job_id}").json()["status"] == status,
        timeout,
        f"job {job_id} never {status}",
    )


# -- 1. full disk ------------------------------------------------------------------------------


@contextlib.contextmanager
def small_tmpfs(path: Path, size: str) -> Iterator[Path]:
    """A tmpfs of ``size`` mounted at ``path`` (root only), unmounted afterwards."""
    path.mkdir(parents=True, exist_ok=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
        capture_output=True,
        check=False,
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@contextlib.contextmanager
def served(tmp_path: Path, **env: str) -> Iterator[Server]:
    """A started ``scanclean serve``, killed on the way out if the test left it running."""
    srv = start_server(tmp_path, MODULE, **env)
    try:
        yield srv
    finally:
        if srv.proc.poll() is None:
            srv.proc.kill()
            srv.proc.wait()


def fill(path: Path, leave: int = 0) -> None:
    """Write zeros into ``path`` until at most ``leave`` bytes stay free."""
    with path.open("wb") as f:
        while True:
            free = os.statvfs(path.parent).f_bavail * os.statvfs(path.parent).f_frsize
            if free <= leave:
                return
            try:
                f.write(b"\0" * min(1 << 20, max(4096, free - leave)))
                f.flush()
            except OSError:
                return


def test_full_disk_refuses_early_and_never_leaves_a_job_running(tmp_path: Path) -> None:
    raw = BUNNY.read_bytes()
    with (
        small_tmpfs(tmp_path / "data", "12m") as data,
        served(
            tmp_path,
            SCANCLEAN_WORKERS="1",
            SCANCLEAN_MIN_FREE_BYTES="0",
            SCANCLEAN_JOB_TTL_S="6",
        ) as srv,
    ):
        assert srv.data_dir == data
        with srv.client() as client:
            # outputs cannot fit: the worker's writes hit ENOSPC
            job_id = client.post("/v1/jobs", files=files(raw)).json()["id"]
            filler = data / "filler"
            fill(filler)
            job = poll(client, job_id)
            assert job["status"] == "failed", job
            assert job["error"]["type"] == "/problems/insufficient-storage"
            assert not (data / "jobs" / job_id / jobfiles.RESULT).exists()
            # disk full: refused before the body is read, with a problem (no 500, no reset)
            r = client.post("/v1/jobs", files=files(raw))
            body = problem_of(r, 507, "insufficient-storage")
            assert body["needed_bytes"] > body["free_bytes"]
            assert client.get("/healthz").status_code == 200
            # once space is back the final state reaches the disk and the job expires
            filler.unlink()
            wait_for(lambda: not (data / "jobs" / job_id).exists(), 20, "failed job never expired")
            text = client.get("/metrics").text
            assert 'scanclean_jobs_rejected_total{reason="disk-full"} 1.0' in text
        assert stop_server(srv) == 0


def test_free_space_below_threshold_refuses_uploads(tmp_path: Path) -> None:
    with (
        small_tmpfs(tmp_path / "data", "4m"),
        served(tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_MIN_FREE_BYTES="0") as srv,
        srv.client() as client,
    ):
        fill(srv.data_dir / "filler", leave=256 * 1024)
        assert client.get("/readyz").status_code == 200
        r = client.post("/v1/jobs", files=files(make_ply(20_000)))  # ~1 MB + outputs
        problem_of(r, 507, "insufficient-storage")
        assert list((srv.data_dir / "jobs").iterdir()) == []
        assert list((srv.data_dir / "tmp").iterdir()) == []


def test_a_read_only_data_disk_is_a_clear_503_and_delete_does_not_pretend(tmp_path: Path) -> None:
    """The data disk remounted read-only under a running server (as an operator, or the
    kernel after disk errors, would): uploads get 503 `storage-unavailable` (they were 500
    `internal-error`), /readyz fails with `data_writable: false` (it said ready), and a
    DELETE that cannot remove the job's folder says so (it answered 204 and the job stayed).
    Once the disk is writable again everything works as before."""
    with (
        small_tmpfs(tmp_path / "data", "64m") as data,
        served(tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_MIN_FREE_BYTES="0") as srv,
    ):
        with srv.client() as client:
            job_id = client.post("/v1/jobs", files=files(make_ply(2000))).json()["id"]
            assert poll(client, job_id)["status"] == "succeeded"
            remount = ["mount", "-o", "remount,ro", str(data)]
            subprocess.run(remount, check=True)
            try:
                for path in ("/v1/jobs", "/v1/denoise"):
                    r = client.post(path, files=files(make_ply(2000)))
                    body = problem_of(r, 503, "storage-unavailable")
                    assert "Read-only file system" in body["detail"], body
                    assert r.headers["retry-after"] == "60"
                ready = client.get("/readyz")
                assert ready.status_code == 503
                assert ready.json()["data_writable"] is False
                r = client.delete(f"/v1/jobs/{job_id}")
                problem_of(r, 503, "storage-unavailable")
                assert client.get(f"/v1/jobs/{job_id}").status_code == 200
                assert client.get(f"/v1/jobs/{job_id}/result").status_code == 200
            finally:
                subprocess.run(["mount", "-o", "remount,rw", str(data)], check=True)
            assert client.get("/readyz").status_code == 200
            assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
            assert client.get(f"/v1/jobs/{job_id}").status_code == 404
            again = client.post("/v1/jobs", files=files(make_ply(2000))).json()["id"]
            assert poll(client, again)["status"] == "succeeded"
            text = client.get("/metrics").text
            assert 'scanclean_jobs_rejected_total{reason="disk-unwritable"} 2.0' in text
        assert stop_server(srv) == 0


# -- 2. damaged state files --------------------------------------------------------------------


def plant(data_dir: Path, state: bytes | JobState) -> str:
    job_id = state.id if isinstance(state, JobState) else new_job_id()
    job_dir = data_dir / "jobs" / job_id
    job_dir.mkdir(parents=True)
    (job_dir / jobfiles.INPUT).write_bytes(make_ply(200))
    (job_dir / jobfiles.PARAMS).write_text("{}")
    raw = state.model_dump_json().encode() if isinstance(state, JobState) else state
    (job_dir / jobfiles.STATE).write_bytes(raw)
    return job_id


def expired_job(job_id: str | None = None) -> JobState:
    old = time.time() - 3600
    return JobState(
        id=job_id or new_job_id(),
        owner="",
        status=JobStatus.SUCCEEDED,
        created_at=old,
        finished_at=old,
    )


def test_damaged_state_files_are_quarantined_and_the_service_carries_on(tmp_path: Path) -> None:
    data = tmp_path / "data"
    empty = plant(data, b"")
    garbage = plant(data, b'{"id": 3')
    srv = start_server(tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_JOB_TTL_S="4")
    with srv.client() as client:
        quarantined = sorted(p.name.split(".")[0] for p in (data / "quarantine").iterdir())
        assert quarantined == sorted([empty, garbage])
        problem_of(client.get(f"/v1/jobs/{empty}"), 410, "job-damaged")
        # at run time: a job whose state file gets damaged answers a problem
        job_id = client.post("/v1/jobs", files=files(make_ply(300))).json()["id"]
        assert poll(client, job_id)["status"] == "succeeded"
        (data / "jobs" / job_id / jobfiles.STATE).write_bytes(b"\0\0\0")
        problem_of(client.get(f"/v1/jobs/{job_id}"), 410, "job-damaged")
        # the sweeper lives on: a damaged and an expired folder planted now are both handled
        late_damaged = plant(data, b"{")
        late_expired = plant(data, expired_job())
        wait_for(
            lambda: (
                not (data / "jobs" / late_expired).exists()
                and not (data / "jobs" / late_damaged).exists()
            ),
            15,
            "sweeper stopped",
        )
        assert '"damaged job folder quarantined"' in srv.log.read_text()
        text = client.get("/metrics").text
        assert "scanclean_jobs_quarantined_total 4.0" in text
        # and a running job still drains on SIGTERM
        running = client.post("/v1/jobs", files=files(make_ply(6000))).json()["id"]
        wait_status(client, running, "running")
    assert stop_server(srv) == 0
    state = jobfiles.read_state(data / "jobs" / running)
    assert state is not None
    assert state.status is JobStatus.SUCCEEDED
    # after a restart the quarantined jobs still answer 410, as the README says (was 404)
    srv = start_server(tmp_path, SCANCLEAN_WORKERS="1")
    with srv.client() as client:
        for damaged in (empty, garbage, job_id, late_damaged):
            problem_of(client.get(f"/v1/jobs/{damaged}"), 410, "job-damaged")
    assert stop_server(srv) == 0
    assert '"service stopped"' in srv.log.read_text()


# -- 3. memory ---------------------------------------------------------------------------------


def test_memory_budget_refuses_big_jobs_and_caps_workers(tmp_path: Path) -> None:
    srv = start_server(
        tmp_path,
        SCANCLEAN_WORKERS="1",
        SCANCLEAN_WORKER_MEMORY_BYTES=str(120 * 2**20),
        SCANCLEAN_TEST_FAULT="exhaust-memory",
    )
    try:
        with srv.client() as client:
            # refused from its header + params before it runs: 40k points, k = 256
            params = {"small_scale": {"k": 256}}
            r = client.post(
                "/v1/jobs",
                files={**files(BUNNY.read_bytes()), "params": (None, json.dumps(params))},
            )
            body = problem_of(r, 413, "over-memory-budget")
            assert body["estimated_bytes"] > body["budget_bytes"] == 120 * 2**20
            assert "MiB" in body["detail"]
            # a job that overruns its estimate fails as out-of-memory; the worker survives
            job_id = client.post("/v1/jobs", files=files(make_ply(300))).json()["id"]
            job = poll(client, job_id)
            assert job["status"] == "failed"
            assert job["error"]["type"] == "/problems/out-of-memory", job["error"]
            assert "120 MiB" in job["error"]["detail"]
            text = client.get("/metrics").text
            assert 'scanclean_pool_restarts_total{reason="crashed"} 0.0' in text
            assert client.get("/readyz").json()["workers_alive"] == 1
    finally:
        srv.proc.kill()
        srv.proc.wait()


def test_a_job_over_the_budget_runs_tiled_in_the_local_pool(tmp_path: Path) -> None:
    # 40k points at their own k (24: the worker measures it) are estimated at 131 MiB untiled
    # (service.budget; measured: 98 MiB); a 120 MiB budget tiles them in the worker
    # (core.tiling) instead of refusing them, and the result is the untiled one.
    import numpy as np

    from scanclean.core.pipeline import denoise
    from scanclean.core.plyio import read_ply

    ply = make_ply(40_000, seed=4, outliers=400, encoding="binary_little_endian")
    srv = start_server(
        tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_WORKER_MEMORY_BYTES=str(120 * 2**20),
        SCANCLEAN_MAX_UPLOAD_BYTES=str(10**7),
    )  # fmt: skip
    try:
        with srv.client() as client:
            job_id = client.post("/v1/jobs", files=files(ply)).json()["id"]
            seen = set()
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline:
                body = client.get(f"/v1/jobs/{job_id}").json()
                seen.add((body["progress"]["stage"], body["progress"]["fraction"]))
                if body["status"] in ("succeeded", "failed"):
                    break
                time.sleep(0.05)
            assert body["status"] == "succeeded", body.get("error", body)
            assert body["stats"]["counts"]["tiles"] >= 2
            # the progress file moved tile by tile
            stage_one = {f for stage, f in seen if stage == "large_scale"} - {0.0, 1.0}
            assert stage_one, seen
            labels = np.asarray(client.get(f"/v1/jobs/{job_id}/labels").json()["labels"])
            untiled = denoise(read_ply(ply).points())
            assert np.mean(labels == untiled.labels) >= 0.999
    finally:
        stop_server(srv)


def test_a_lone_job_uses_every_core_and_a_busy_pool_one_each(tmp_path: Path) -> None:
    srv = start_server(tmp_path, SCANCLEAN_WORKERS="2")
    try:
        with srv.client() as client:
            lone = client.post("/v1/jobs", files=files(make_ply(2_000))).json()["id"]
            poll(client, lone)
            stats = jobfiles.read_json(srv.data_dir / "jobs" / lone / jobfiles.STATS)
            assert stats["numba_threads"] == (os.cpu_count() or 1)
            busy = [
                client.post("/v1/jobs", files=files(make_ply(20_000, seed=i))).json()["id"]
                for i in range(4)
            ]
            for job_id in busy:
                poll(client, job_id)
            threads = [
                jobfiles.read_json(srv.data_dir / "jobs" / j / jobfiles.STATS)["numba_threads"]
                for j in busy
            ]
            # the jobs that started while another ran or waited had one thread each
            assert threads.count(1) >= 2, threads
    finally:
        stop_server(srv)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: every job has one thread")
def test_a_lone_job_drops_to_one_thread_when_another_job_comes(tmp_path: Path) -> None:
    srv = start_server(tmp_path, SCANCLEAN_WORKERS="2")
    try:
        with srv.client() as client:
            big = client.post("/v1/jobs", files=files(make_ply(150_000, seed=1))).json()["id"]
            for _ in range(600):  # until it is past its first report: its kernels have started
                body = client.get(f"/v1/jobs/{big}").json()
                if body["status"] != "queued" and body["progress"]["stage"] != "starting":
                    break
                time.sleep(0.05)
            assert body["status"] == "running", body
            # Long enough to outlast the big job's longest stretch between two reports.
            second = client.post("/v1/jobs", files=files(make_ply(60_000, seed=2))).json()["id"]
            assert poll(client, second)["status"] == "succeeded"
            assert poll(client, big)["status"] == "succeeded"
            stats = jobfiles.read_json(srv.data_dir / "jobs" / big / jobfiles.STATS)
            assert stats["numba_threads"] == (os.cpu_count() or 1)  # it started alone
            assert stats["numba_threads_at_end"] == 1  # and gave a core to the newcomer
            second_stats = jobfiles.read_json(srv.data_dir / "jobs" / second / jobfiles.STATS)
            assert second_stats["numba_threads"] == 1
    finally:
        stop_server(srv)


# -- 5. orphaned workers -----------------------------------------------------------------------


def test_workers_die_with_a_killed_server_and_final_states_stay(tmp_path: Path) -> None:
    srv = start_server(tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_TEST_FAULT="hang-worker")
    with srv.client() as client:
        job_id = client.post("/v1/jobs", files=files(make_ply(300))).json()["id"]
        wait_status(client, job_id, "running")
    state = jobfiles.read_state(srv.data_dir / "jobs" / job_id)
    assert state is not None
    assert state.worker_pid is not None
    srv.proc.send_signal(signal.SIGKILL)
    srv.proc.wait()
    wait_for(lambda: not pid_alive(state.worker_pid or 0), 5, "orphaned worker still alive")
    again = start_server(tmp_path, SCANCLEAN_WORKERS="1")
    with again.client() as client:
        failed = client.get(f"/v1/jobs/{job_id}").json()
        assert failed["status"] == "failed"
        assert failed["error"]["type"] == "/problems/server-restarted"
    assert stop_server(again) == 0
    # a final state is never replaced, whoever tries
    job_dir = srv.data_dir / "jobs" / job_id
    late = state.model_copy(update={"status": JobStatus.SUCCEEDED})
    assert jobfiles.commit_state(job_dir, late).status is JobStatus.FAILED
    final = jobfiles.read_state(job_dir)
    assert final is not None
    assert final.status is JobStatus.FAILED


# -- 6. clean shutdown -------------------------------------------------------------------------


def test_sigterm_answers_waiting_clients_and_requeues_within_grace(tmp_path: Path) -> None:
    grace = 2.0
    srv = start_server(
        tmp_path,
        SCANCLEAN_WORKERS="1",
        SCANCLEAN_SHUTDOWN_GRACE_S=str(grace),
        SCANCLEAN_TEST_FAULT="hang-worker",
    )
    answers: list[httpx.Response] = []

    def one_shot() -> None:
        with srv.client() as c:
            answers.append(c.post("/v1/denoise", files=files(make_ply(300))))

    waiting = threading.Thread(target=one_shot)
    waiting.start()
    wait_for(lambda: any((srv.data_dir / "jobs").iterdir()), 20, "no job admitted")
    job_id = next((srv.data_dir / "jobs").iterdir()).name
    with srv.client() as client:
        wait_status(client, job_id, "running")
    t0 = time.monotonic()
    assert stop_server(srv) == 0
    took = time.monotonic() - t0
    waiting.join(10)
    assert took < grace + 5, f"exit took {took:.1f} s"
    body = problem_of(answers[0], 503, "draining")
    assert body["job_id"] == job_id
    assert answers[0].headers["retry-after"]
    state = jobfiles.read_state(srv.data_dir / "jobs" / job_id)
    assert state is not None
    assert state.status is JobStatus.QUEUED
    again = start_server(tmp_path, SCANCLEAN_WORKERS="1")
    with again.client() as client:
        assert poll(client, job_id)["status"] == "succeeded"
    assert stop_server(again) == 0


@dataclass
class SlowUpload:
    """A ``POST /v1/jobs`` of ``body`` sent 1 KiB every 0.05 s (20 KB/s, 2.5 times the rate
    floor) from a thread: its answer or transport error, and when it came."""

    url: str
    body: bytes
    headers: dict[str, str] = field(default_factory=dict)
    sent: int = 0
    answer: httpx.Response | Exception | None = None
    answered_at: float = 0.0
    thread: threading.Thread | None = None

    def start(self) -> SlowUpload:
        self.thread = threading.Thread(target=self._post, daemon=True)
        self.thread.start()
        return self

    def _chunks(self) -> Iterator[bytes]:
        for at in range(0, len(self.body), 1024):
            time.sleep(0.05)
            self.sent = at
            yield self.body[at : at + 1024]

    def _post(self) -> None:
        headers = self.headers | {
            "content-type": "multipart/form-data; boundary=b0undary",
            "content-length": str(len(self.body)),
        }
        try:
            self.answer = httpx.post(
                self.url + "/v1/jobs", content=self._chunks(), headers=headers, timeout=60
            )
        except httpx.HTTPError as exc:
            self.answer = exc
        self.answered_at = time.monotonic()

    def response(self) -> httpx.Response:
        assert self.thread is not None
        self.thread.join(30)
        assert isinstance(self.answer, httpx.Response), repr(self.answer)
        return self.answer


def multipart(scan: bytes) -> bytes:
    """A form with the one part ``scan``, as :class:`SlowUpload` sends it."""
    return (
        b'--b0undary\r\ncontent-disposition: form-data; name="scan"; filename="big.ply"\r\n'
        b"content-type: application/octet-stream\r\n\r\n" + scan + b"\r\n--b0undary--\r\n"
    )


def test_uploads_in_progress_at_sigterm_get_503_draining_not_500(tmp_path: Path) -> None:
    """An upload still being received when uvicorn's shutdown timed out was cancelled, and
    uvicorn answered it with its plain-text 500. Now an upload for a new job is answered
    503 draining at the signal (it could not be admitted any more), and a retry of an
    admitted job's request, which the drain still lets finish, once the drain is over; both
    problem+json with Retry-After, nothing of them left in DATA_DIR/tmp, the admitted job
    kept and run at the next start."""
    grace = 3.0
    # 320 kB: 16 s to send slowly, longer than the grace period + uvicorn's margin (8 s)
    body = multipart(make_ply(20_000, outliers=0, encoding="binary_little_endian"))
    with served(
        tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_SHUTDOWN_GRACE_S=str(grace),
        SCANCLEAN_TEST_FAULT="hang-worker",
    ) as srv:  # fmt: skip
        key = {"Idempotency-Key": "station-7-scan-1"}
        with srv.client() as client:
            first = client.post("/v1/jobs", content=body, headers=key | {
                "content-type": "multipart/form-data; boundary=b0undary",
            })  # fmt: skip
            assert first.status_code == 202, first.text
            job_id = first.json()["id"]
            wait_status(client, job_id, "running")  # hangs: the drain takes the grace period
        new = SlowUpload(srv.url, body).start()
        retry = SlowUpload(srv.url, body, key).start()  # the first's answer was lost
        wait_for(lambda: min(new.sent, retry.sent) > 1 << 14, 20, "uploads stalled")
        signalled = time.monotonic()
        srv.proc.send_signal(signal.SIGTERM)
        refused = new.response()
        stopped = retry.response()
        assert srv.proc.wait(grace + 10) == 0
        exited = time.monotonic()
    log = srv.log.read_text()
    for r in (refused, stopped):
        problem_of(r, 503, "draining")
        assert int(r.headers["retry-after"]) >= 1
        assert r.headers["connection"] == "close"
        assert "upload was stopped after" in r.json()["detail"]
    assert new.answered_at - signalled < 1.5  # at the signal, not after the whole body
    assert "admits no new jobs" in refused.json()["detail"]
    assert grace - 0.5 < retry.answered_at - signalled < exited - signalled  # at the drain's end
    assert "same Idempotency-Key" in stopped.json()["detail"]
    assert new.sent < len(body) // 2
    assert retry.sent < len(body) // 2
    assert "Exception in ASGI application" not in log
    assert '"status": 500' not in log
    assert list((srv.data_dir / "tmp").iterdir()) == []
    assert [p.name for p in (srv.data_dir / "jobs").iterdir()] == [job_id]
    state = jobfiles.read_state(srv.data_dir / "jobs" / job_id)
    assert state is not None
    assert state.status is JobStatus.QUEUED
    again = start_server(tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_SHUTDOWN_GRACE_S="1")
    try:
        with again.client() as client:
            wait_for(
                lambda: (
                    client.get(f"/v1/jobs/{job_id}").json()["status"] in ("running", "succeeded")
                ),
                60,
                "the kept job did not run again",
            )
            replay = client.post("/v1/jobs", content=body, headers=key | {
                "content-type": "multipart/form-data; boundary=b0undary",
            })  # fmt: skip
            assert (replay.status_code, replay.json()["id"]) == (202, job_id)
    finally:
        assert stop_server(again) == 0


def test_numpy_short_writes_on_a_full_disk_are_disk_full(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """np.save to a file the disk cannot hold raises OSError("80000 requested and 3968
    written") without an errno; is_disk_full did not know it, so a job whose labels hit a
    full disk ended internal-error instead of insufficient-storage."""
    with small_tmpfs(tmp_path / "data", "1m") as data:
        fill(data / "filler", leave=8192)
        labels = np.zeros(1_000_000, np.uint8)
        with pytest.raises(OSError, match="requested and") as info:
            jobfiles.atomic_write_with(data / jobfiles.LABELS, lambda f: np.save(f, labels))
        assert info.value.errno is None
        assert [p.name for p in data.iterdir()] == ["filler"]  # no temporary left
    assert jobfiles.is_disk_full(info.value)
    assert not jobfiles.is_disk_full(OSError("a read error without errno"))
    state = JobState(id=new_job_id(), owner="", created_at=jobfiles.now())
    with caplog.at_level(logging.WARNING, logger="scanclean.worker"):
        doc = worker._unexpected_error(info.value, state)
    assert doc["type"] == "/problems/insufficient-storage"
    assert "disk full while writing outputs" in caplog.messages
