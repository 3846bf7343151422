"""scanclean.client and ``scanclean submit`` against a real ``scanclean serve`` on loopback."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import importlib
import inspect
import io
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "service"))
from _svc import LiveServer, free_port, live_server, make_ply

from scanclean.cli import main
from scanclean.client import AsyncClient, Client, RemoteError, RetryPolicy
from scanclean.core.plyio import read_ply
from scanclean.service import jobfiles

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]

KEY = "station-key"
#: Quick polls, short waits: the tests' jobs take about a second.
FAST = RetryPolicy(max_wait_s=60, backoff_s=0.1, poll_s=0.05, max_poll_s=0.5)


@pytest.fixture(scope="module")
def busy_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """One worker and no queue: every job beyond the running one gets 503 + Retry-After."""
    tmp = tmp_path_factory.mktemp("busy")
    env = {"SCANCLEAN_WORKERS": "1", "SCANCLEAN_QUEUE_SIZE": "0", "SCANCLEAN_API_KEYS": KEY}
    with live_server(tmp, **env) as server:
        yield server


@pytest.fixture(scope="module")
def open_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A service without API keys (as the README's examples assume)."""
    with live_server(tmp_path_factory.mktemp("open"), SCANCLEAN_WORKERS="1") as server:
        yield server


def _jobs(server: LiveServer) -> list[Path]:
    return sorted((server.data_dir / "jobs").iterdir())


def _scans(folder: Path, sizes: list[int]) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, n in enumerate(sizes):
        path = folder / f"scan{i}.ply"
        path.write_bytes(make_ply(n, seed=i, outliers=10))
        paths.append(path)
    return paths


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def _requests(server: LiveServer, status: int) -> int:
    """Requests to POST /v1/jobs answered with ``status``, from the server's JSON log."""
    count = 0
    for line in server.log.read_text().splitlines():
        try:
            doc = json.loads(line)
        except ValueError:
            continue
        if doc.get("msg") == "request" and doc.get("path") == "/v1/jobs":
            count += doc.get("status") == status and doc.get("method") == "POST"
    return count


# ------------------------------------------------------------------------------- overload


def test_overload_is_retried_and_every_scan_is_done_exactly_once(
    busy_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sizes = [400, 500, 600, 700, 800]
    scans = _scans(tmp_path / "in", sizes)
    out, labels = tmp_path / "out", tmp_path / "labels"
    out.mkdir()
    labels.mkdir()
    before = set(_jobs(busy_server))
    refused_before = _requests(busy_server, 503)
    code, stdout, err = _run(
        capsys, "submit", str(tmp_path / "in" / "*.ply"), "--server", busy_server.url,
        "--api-key", KEY, "-o", str(out), "--labels", str(labels), "--jobs", "5",
    )  # fmt: skip
    assert code == 0, err
    assert _requests(busy_server, 503) > refused_before  # the queue of 0 did refuse uploads
    created = set(_jobs(busy_server)) - before
    assert len(created) == len(scans)  # one job per scan: no retry created a second one
    assert len(stdout.splitlines()) == len(scans)
    for scan, n in zip(scans, sizes, strict=True):
        cloud = read_ply(out / f"{scan.stem}.clean.ply")
        assert cloud.vertex_property_names[:4] == ("x", "y", "z", "intensity")
        label = np.load(labels / f"{scan.stem}.labels.npy")
        assert label.shape == (n + 10,)  # this scan's labels, not another's
        assert int((label == 0).sum()) == cloud.vertex_count
        assert f"{scan} -> " in stdout


def test_a_lost_response_is_retried_with_the_same_idempotency_key(
    busy_server: LiveServer,
) -> None:
    """The first upload reaches the server, its answer is lost: the retry must get the same
    job back (Idempotent-Replayed), not a second one."""
    seen: list[tuple[str | None, str | None]] = []

    class LosesFirstAnswer(httpx.HTTPTransport):
        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = super().handle_request(request)
            if request.method == "POST":
                response.read()
                seen.append(
                    (request.headers.get("idempotency-key"),
                     response.headers.get("idempotent-replayed"))
                )  # fmt: skip
                if len(seen) == 1:
                    raise httpx.ReadError("connection reset (injected)", request=request)
            return response

    before = set(_jobs(busy_server))
    with Client(busy_server.url, KEY, policy=FAST, transport=LosesFirstAnswer(), seed=1) as c:
        outcome = c.denoise(make_ply(500, seed=9), labels=False)
    assert len(seen) == 2
    (key1, replayed1), (key2, replayed2) = seen
    assert key1 == key2 is not None
    assert (replayed1, replayed2) == (None, "true")
    assert len(set(_jobs(busy_server)) - before) == 1
    assert outcome.submissions == 1
    assert read_ply(outcome.result).vertex_count == outcome.job["stats"]["counts"]["kept"]


def test_broken_downloads_are_fetched_again(busy_server: LiveServer) -> None:
    """The result breaks off mid-body once and the labels once: both are fetched again."""
    broken: list[str] = []

    class BreaksEachDownloadOnce(httpx.HTTPTransport):
        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = super().handle_request(request)
            path = request.url.path
            if path.endswith(("/result", "/labels")) and path not in broken:
                broken.append(path)
                response.close()
                raise httpx.RemoteProtocolError("peer closed mid-body (injected)")
            return response

    with Client(busy_server.url, KEY, policy=FAST, transport=BreaksEachDownloadOnce()) as c:
        outcome = c.denoise(make_ply(450, seed=11))
    assert len(broken) == 2
    assert outcome.labels is not None
    assert outcome.labels.shape == (460,)
    assert read_ply(outcome.result).vertex_count == int((outcome.labels == 0).sum())


class _CutOff(httpx.SyncByteStream):
    """A body that breaks off after ``keep`` bytes."""

    def __init__(self, inner: httpx.SyncByteStream, keep: int) -> None:
        self.inner, self.keep = inner, keep

    def __iter__(self) -> Iterator[bytes]:
        left = self.keep
        for chunk in self.inner:
            if len(chunk) >= left:
                yield chunk[:left]
                raise httpx.ReadError("connection reset mid-body (injected)")
            left -= len(chunk)
            yield chunk

    def close(self) -> None:
        self.inner.close()


def test_a_result_cut_off_mid_body_is_resumed_where_it_stopped(busy_server: LiveServer) -> None:
    """The second request asks only for the rest (it fetched the whole file again)."""
    asked: list[tuple[str | None, int, int]] = []  # Range sent, status, body bytes sent

    class CutsTheResultOnce(httpx.HTTPTransport):
        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = super().handle_request(request)
            if request.url.path.endswith("/result"):
                size = int(response.headers["content-length"])
                asked.append((request.headers.get("range"), response.status_code, size))
                if len(asked) == 1:
                    assert isinstance(response.stream, httpx.SyncByteStream)
                    response.stream = _CutOff(response.stream, size // 3)
            return response

    with Client(busy_server.url, KEY, policy=FAST, transport=CutsTheResultOnce()) as c:
        outcome = c.denoise(make_ply(450, seed=12))
        whole = c.result(outcome.job["id"])
    size = asked[0][2]
    assert asked[:2] == [(None, 200, size), (f"bytes={size // 3}-", 206, size - size // 3)]
    assert outcome.result == whole
    assert read_ply(outcome.result).vertex_count == outcome.job["stats"]["counts"]["kept"]


def test_a_job_lost_with_its_dask_cluster_is_submitted_again() -> None:
    jobs: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        path = request.url.path
        if request.method == "POST":
            jobs.append(f"job{len(jobs)}")
            return httpx.Response(202, json={"id": jobs[-1], "status": "queued"})
        if path.endswith("/result"):
            return httpx.Response(200, content=b"ply")
        if path == "/v1/jobs/job0":
            lost = {"type": "/problems/cluster-unavailable", "detail": "lost (injected)"}
            return httpx.Response(200, json={"id": "job0", "status": "failed", "error": lost})
        return httpx.Response(200, json={"id": jobs[-1], "status": "succeeded"})

    with Client("http://station.test", policy=FAST, transport=httpx.MockTransport(handler)) as c:
        outcome = c.denoise(make_ply(100), labels=False)
    assert (jobs, outcome.submissions, outcome.result) == (["job0", "job1"], 2, b"ply")


def test_the_async_client_resumes_a_result_too() -> None:
    """The same through AsyncClient (``scanclean submit``), on a mock service: cut after 7 of
    20 bytes, then a 206 of the 13 left."""
    body, etag, asked = bytes(range(20)), '"v1"', []

    class CutAfterSeven(httpx.AsyncByteStream):
        async def __aiter__(self) -> AsyncIterator[bytes]:
            yield body[:7]
            raise httpx.ReadError("connection reset mid-body (injected)")

    def handler(request: httpx.Request) -> httpx.Response:
        asked.append((request.headers.get("range"), request.headers.get("if-range")))
        headers = {"accept-ranges": "bytes", "etag": etag, "content-length": "20"}
        if len(asked) == 1:
            return httpx.Response(200, headers=headers, stream=CutAfterSeven())
        rest = {**headers, "content-length": "13", "content-range": "bytes 7-19/20"}
        return httpx.Response(206, headers=rest, content=body[7:])

    async def main() -> bytes:
        transport = httpx.MockTransport(handler)
        async with AsyncClient("http://station.test", policy=FAST, transport=transport) as c:
            return await c.result("some-job")

    assert asyncio.run(main()) == body
    assert asked == [(None, None), ("bytes=7-", etag)]


# --------------------------------------------------------------------------- bad requests


def test_a_wrong_key_is_exit_3_and_one_line(
    busy_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (scan,) = _scans(tmp_path, [300])
    code, out, err = _run(
        capsys, "submit", str(scan), "--server", busy_server.url, "--api-key", "wrong", "-q"
    )
    assert code == 3
    assert out == ""
    (line,) = err.splitlines()
    assert line.startswith(f"scanclean: error: {scan}: unauthorized: ")
    assert not scan.with_name("scan0.clean.ply").exists()


@pytest.mark.parametrize(
    ("content", "where", "kind"),
    [
        (b"hello, not a ply\n", "at upload", "unsupported-format"),  # no format: 415
        (b"ply\nformat ascii 1.0\nelement vertex\nend_header\n", "at upload",
         "malformed-ply"),  # refused by the header check: 422
        (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
         b"property float z\nend_header\n0 0 0\n1 1\n", "in the worker",
         "malformed-ply"),  # the job fails
    ],
)  # fmt: skip
def test_a_malformed_scan_is_exit_1_naming_the_problem(
    content: bytes,
    where: str,
    kind: str,
    busy_server: LiveServer,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    scan = tmp_path / "bad.ply"
    scan.write_bytes(content)
    code, _, err = _run(
        capsys, "submit", str(scan), "--server", busy_server.url, "--api-key", KEY, "-q"
    )
    assert code == 1, (where, err)
    (line,) = err.splitlines()
    assert f"{kind}: " in line, where


def test_invalid_params_are_exit_2(
    busy_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (scan,) = _scans(tmp_path, [300])
    code, _, err = _run(capsys, "submit", str(scan), "--server", busy_server.url, "--k", "2")
    assert code == 2
    assert "small_scale.k [--k]" in err  # checked locally, before any upload


def test_an_unreachable_server_gives_up_within_max_wait(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (scan,) = _scans(tmp_path, [300])
    url = f"http://127.0.0.1:{free_port()}"
    start = time.monotonic()
    code, _, err = _run(capsys, "submit", str(scan), "--server", url, "--max-wait", "1.5", "-q")
    assert code == 4
    assert time.monotonic() - start < 10
    assert f"unavailable: POST {url}/v1/jobs gave up after waiting" in err


# ------------------------------------------------------------------------------- outputs


def test_output_folders_ending_with_a_slash_are_created(
    open_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's `-o cleaned/ --jobs 4` into folders that do not exist yet (it was "with
    several scans -o must be an existing folder")."""
    sizes = [300, 350]
    scans = _scans(tmp_path / "in", sizes)
    out, labels = tmp_path / "new" / "cleaned", tmp_path / "new" / "labels"
    code, stdout, err = _run(
        capsys, "submit", str(tmp_path / "in" / "*.ply"), "--server", open_server.url,
        "-o", f"{out}/", "--labels", f"{labels}/", "--jobs", "4", "-q",
    )  # fmt: skip
    assert code == 0, err
    assert len(stdout.splitlines()) == len(scans)
    for scan, n in zip(scans, sizes, strict=True):
        label = np.load(labels / f"{scan.stem}.labels.npy")
        assert label.shape == (n + 10,)
        assert read_ply(out / f"{scan.stem}.clean.ply").vertex_count == int((label == 0).sum())


def test_a_scan_that_is_another_scans_output_is_skipped(
    open_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`submit 'in/*.ply'` run again matched the first run's NAME.clean.ply beside each scan
    and submitted it too (NAME.clean.clean.ply), while the job of NAME.ply replaced it."""
    scans = _scans(tmp_path / "in", [300, 350])
    earlier = [scan.with_name(f"{scan.stem}.clean.ply") for scan in scans]
    for scan, left in zip(scans, earlier, strict=True):  # what the first run left
        left.write_bytes(scan.read_bytes())
    before = set(_jobs(open_server))
    code, stdout, err = _run(
        capsys, "submit", str(tmp_path / "in" / "*.ply"), "--server", open_server.url, "-q"
    )
    assert code == 0, err
    assert err.splitlines() == [
        f"scanclean: {left}: skipped, it is an output of {scan} in this run"
        for scan, left in zip(scans, earlier, strict=True)
    ]
    assert len(set(_jobs(open_server)) - before) == len(scans)
    assert sorted(path.name for path in (tmp_path / "in").iterdir()) == [
        "scan0.clean.ply", "scan0.ply", "scan1.clean.ply", "scan1.ply",
    ]  # fmt: skip
    for scan, left in zip(scans, earlier, strict=True):
        assert f"{scan} -> {left}: " in stdout
        assert read_ply(left).vertex_count < read_ply(scan).vertex_count  # cleaned again


def test_the_output_extension_picks_the_format_the_service_writes(
    open_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`submit scan.las -o clean.ply` wrote the service's LAS answer into clean.ply; it now
    asks for the format the extension names (as `denoise -o` does). An extension that names
    no format is a usage error, before anything is sent."""
    from scanclean.core.formats import detect_format, write_cloud

    scan = tmp_path / "site.las"
    write_cloud(scan, read_ply(make_ply(400, outliers=10)), format="las")
    for name, fmt in (("clean.ply", "ply"), ("clean.pcd", "pcd"), ("site.clean.las", "las")):
        code, _, err = _run(
            capsys, "submit", str(scan), "--server", open_server.url, "-o", str(tmp_path / name)
        )
        assert code == 0, err
        assert detect_format((tmp_path / name).read_bytes()[:4096]) == fmt, name
    before = set(_jobs(open_server))
    code, _, err = _run(
        capsys, "submit", str(scan), "--server", open_server.url, "-o", str(tmp_path / "x.obj")
    )
    assert code == 2
    assert "no format has the extension '.obj'" in err
    assert "output.format in --params" in err
    assert set(_jobs(open_server)) == before


# ------------------------------------------------------------------------------- restart


def test_a_server_restart_mid_poll_loses_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """SIGTERM while the first job runs: it finishes within the grace period, the queued
    ones wait on disk, a new server on the same port and data runs them, and the client rides
    out the refused connections in between."""
    sizes = [3000, 600, 700]
    scans = _scans(tmp_path / "in", sizes)
    out = tmp_path / "out"
    out.mkdir()
    env = {
        "SCANCLEAN_WORKERS": "1",
        "SCANCLEAN_QUEUE_SIZE": "8",
        "SCANCLEAN_SHUTDOWN_GRACE_S": "30",
    }
    with live_server(tmp_path / "srv", **env) as server:
        result: dict[str, Any] = {}

        def submit() -> None:
            result["code"] = main(
                ["submit", *map(str, scans), "--server", server.url, "-o", str(out), "-q"]
            )

        client = threading.Thread(target=submit, daemon=True)
        client.start()
        _wait_for(lambda: _statuses(server).count("running") == 1, "a running job")
        server.restart()
        client.join(120)
        assert not client.is_alive(), "the client did not finish after the restart"
        assert result["code"] == 0, capsys.readouterr().err
        statuses = _statuses(server)
    assert statuses == ["succeeded"] * len(scans)  # three jobs, none twice, none lost
    for scan in scans:
        assert read_ply(out / f"{scan.stem}.clean.ply").vertex_count > 0
    assert server.log.read_text().count('"service stopped"') >= 2


def _statuses(server: LiveServer) -> list[str]:
    states = [jobfiles.read_state(d) for d in (server.data_dir / "jobs").iterdir()]
    return [s.status.value for s in states if s is not None]


def _wait_for(condition: Any, what: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"no {what} after {timeout} s"
        time.sleep(0.02)


# ------------------------------------------------------------------------ library client


def test_the_sync_client_step_by_step(busy_server: LiveServer) -> None:
    with Client(busy_server.url, KEY, policy=FAST) as c:
        job = c.submit(make_ply(400, seed=5), params={"small_scale": {"k": 20}}, filename="a.ply")
        assert job["status"] in ("queued", "running")
        seen: list[str] = []
        final = c.wait(job["id"], on_job=lambda j: seen.append(j["progress"]["stage"]))
        assert final["status"] == "succeeded"
        assert seen[-1] == "done"
        assert final["resolved_params"]["small_scale"]["k"] == 20
        labels = c.labels(job["id"])
        assert labels.dtype == np.uint8
        assert labels.shape == (410,)
        cloud = read_ply(io.BytesIO(c.result(job["id"])))
        assert cloud.vertex_count == int((labels == 0).sum())
        c.delete(job["id"])
        with pytest.raises(RemoteError) as info:
            c.get_job(job["id"])
        assert info.value.kind == "unknown-job"
        assert info.value.status == 404


# ------------------------------------------------------------------- generated client


def test_operation_ids_are_readable() -> None:
    doc = json.loads((REPO / "openapi.json").read_text())
    ids = {
        op["operationId"]
        for path in doc["paths"].values()
        for method, op in path.items()
        if method in ("get", "post", "put", "delete", "patch")
    }
    assert {"submitJob", "getJob", "getJobResult", "getJobLabels", "deleteJob"} <= ids
    assert all(re.fullmatch(r"[a-z]+(?:[A-Z][a-z]+)*", i) for i in ids), ids


def test_a_client_generated_from_openapi_json_runs_a_job(
    busy_server: LiveServer, tmp_path: Path
) -> None:
    """openapi-python-client turns the committed openapi.json into a working client."""
    pytest.importorskip("openapi_python_client", reason="openapi-python-client (dev extra)")
    bin_dir = Path(sys.executable).parent
    env = os.environ | {"PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}"}
    run = subprocess.run(
        [str(bin_dir / "openapi-python-client"), "generate", "--path", str(REPO / "openapi.json"),
         "--meta", "none", "--output-path", str(tmp_path / "scanclean_client")],
        capture_output=True, text=True, env=env, timeout=120, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    sys.path.insert(0, str(tmp_path))
    try:
        generated = importlib.import_module("scanclean_client")
        jobs = importlib.import_module("scanclean_client.api.jobs")
        models = importlib.import_module("scanclean_client.models")
        types_ = importlib.import_module("scanclean_client.types")
        for name in ("submit_job", "get_job", "get_job_result"):
            importlib.import_module(f"scanclean_client.api.jobs.{name}")
        # security is optional in the document: the generated plain Client serves an open
        # server as it is and a server with keys with the header
        accepted = str(inspect.signature(jobs.submit_job.sync).parameters["client"].annotation)
        assert re.search(r"(?<!Authenticated)Client", accepted), accepted
        auth = {"Authorization": f"Bearer {KEY}"}
        with generated.Client(base_url=busy_server.url, headers=auth) as client:
            upload = models.JobUpload(
                scan=types_.File(payload=io.BytesIO(make_ply(500, seed=21)), file_name="g.ply")
            )
            job = jobs.submit_job.sync(client=client, body=upload, idempotency_key="generated-1")
            assert isinstance(job, models.Job), job
            deadline = time.monotonic() + 60
            while (state := jobs.get_job.sync(job.id, client=client)).status.value not in (
                "succeeded", "failed"
            ):  # fmt: skip
                assert time.monotonic() < deadline
                time.sleep(0.1)
            assert state.status.value == "succeeded"
            result = jobs.get_job_result.sync_detailed(job.id, client=client)
            assert result.status_code == 200
            assert read_ply(result.content).vertex_count == state.stats.counts.kept
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m.split(".")[0] == "scanclean_client"]:
            del sys.modules[name]


# --------------------------------------------------------------------------------- README


@pytest.mark.parametrize("which", ["httpx by hand", "station client"])
def test_the_readme_http_examples_run(which: str, open_server: LiveServer, tmp_path: Path) -> None:
    from test_cli import readme_blocks

    blocks = readme_blocks("### Submitting a scan over HTTP")
    assert len(blocks) == 2
    code = blocks[0 if which == "httpx by hand" else 1]
    (tmp_path / "scan.ply").write_bytes(make_ply(600, seed=31))
    env = os.environ | {"PYTHONPATH": str(REPO)}
    run = subprocess.run(
        [sys.executable, "-c", code.replace("http://localhost:8000", open_server.url)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    assert read_ply(tmp_path / "clean.ply").vertex_count > 500


def test_ctrl_c_in_submit_names_the_job_that_goes_on(tmp_path: Path) -> None:
    """Ctrl-C stops `scanclean submit` waiting (exit 130), not the job: it says which job goes
    on and where its result will be (it only said "interrupted"), and the job still ends."""
    scan = tmp_path / "big.ply"
    scan.write_bytes(make_ply(300_000, outliers=0, encoding="binary_little_endian"))
    env = {"SCANCLEAN_WORKERS": "1", "SCANCLEAN_SHUTDOWN_GRACE_S": "0"}
    with live_server(tmp_path / "srv", **env) as server:
        # Ctrl-C as a terminal sends it: to a process that takes SIGINT. A suite run with
        # SIGINT ignored (a background job of a non-interactive shell, nohup) hands that on to
        # its children, and an ignored SIGINT rightly stays ignored (the job ran to its end,
        # exit 0). A handled one is reset to the default by exec.
        ignored = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            proc = subprocess.Popen(
                [sys.executable, "-m", "scanclean", "submit", str(scan), "--server", server.url,
                 "-o", str(tmp_path / "out.ply"), "-q"],
                cwd=REPO, stderr=subprocess.PIPE, text=True,
            )  # fmt: skip
        finally:
            signal.signal(signal.SIGINT, ignored)
        _wait_for(lambda: "running" in _statuses(server), "a running job")
        # The server may start the job before its answer to the upload reaches the client;
        # wait until the client polls its job (before that it has no job id to name).
        polled = '"method": "GET", "path": "/v1/jobs/'
        _wait_for(lambda: polled in server.log.read_text(), "a poll of the job")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        (job_dir,) = _jobs(server)
        job_id = job_dir.name
        assert f"job {job_id} goes on at {server.url}" in err, err
        assert f"{server.url}/v1/jobs/{job_id}/result" in err
        with Client(server.url, policy=FAST) as client:
            assert client.wait(job_id)["status"] == "succeeded"


def test_a_cancelled_request_is_not_retried() -> None:
    """httpx may report the cancellation of a request in flight as a transport error
    (encode/httpx#2381); the retry loop then swallowed Ctrl-C and `submit` ran its job to the
    end (seen once in a full suite run). A cancelled task must end cancelled, at once."""
    calls = 0

    async def handler(request: httpx.Request) -> httpx.Response:
        nonlocal calls
        calls += 1
        if calls == 1:  # the request in flight when Ctrl-C comes
            try:
                await asyncio.sleep(30)
            except asyncio.CancelledError:
                raise httpx.ConnectError("cancelled mid-request", request=request) from None
        return httpx.Response(200, json={"id": "some-job", "status": "succeeded"})

    async def main() -> float:
        policy = RetryPolicy(max_wait_s=5, backoff_s=0.05, poll_s=0.05, max_poll_s=0.1)
        transport = httpx.MockTransport(handler)
        async with AsyncClient("http://station.test", policy=policy, transport=transport) as c:
            task = asyncio.create_task(c.wait("some-job"))
            await asyncio.sleep(0.1)
            start = time.monotonic()
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            return time.monotonic() - start

    assert asyncio.run(main()) < 1.0


def test_retry_after_zero_is_not_retried_at_once_for_ever() -> None:
    """A service answering 503 with "Retry-After: 0" every time: each retry waits at least
    the first back-off, so max_wait_s ends it (the pauses were 0 and the loop never did)."""
    calls = 0

    def handler(request: httpx.Request) -> httpx.Response:
        nonlocal calls
        calls += 1
        if calls > 1000:  # the old loop: end the test instead of spinning for ever
            return httpx.Response(418)
        return httpx.Response(503, headers={"Retry-After": "0"}, json={"type": "/problems/x"})

    policy = RetryPolicy(max_wait_s=0.3, backoff_s=0.05)
    with (
        Client("http://station.test", policy=policy, transport=httpx.MockTransport(handler)) as c,
        pytest.raises(RemoteError, match="gave up after waiting"),
    ):
        c.submit(make_ply(100))
    assert calls <= 0.3 / 0.05 + 1


@pytest.mark.parametrize("url", ["127.0.0.1:8000", "not-a-url", "ftp://x", "http://h:8000/?q=1"])
def test_a_client_for_a_url_that_is_no_service_fails_at_once(url: str) -> None:
    """httpx reports a scheme it cannot speak at the first request, as a transport error the
    client retried for max_wait_s (5 minutes by default) before it said anything."""
    with pytest.raises(ValueError, match="is not a service URL"):
        Client(url)


def _refusal(status: int, slug: str) -> httpx.Response:
    """A problem answer asking to come back at once (``Retry-After: 0``)."""
    return httpx.Response(
        status,
        headers={"Retry-After": "0", "Content-Type": "application/problem+json"},
        json={"type": f"/problems/{slug}", "status": status},
    )


def test_an_idempotency_key_still_in_use_is_retried() -> None:
    """The service answers 409 idempotency-key-in-use while an earlier attempt with the same
    key is still being admitted (a retry after a response timeout can overtake it); the
    client raised it as a failure instead of waiting Retry-After and getting the job."""
    keys: list[str] = []

    def handler(request: httpx.Request) -> httpx.Response:
        keys.append(request.headers["idempotency-key"])
        if len(keys) == 1:
            return _refusal(409, "idempotency-key-in-use")
        return httpx.Response(202, json={"id": "the-job", "status": "queued"})

    policy = RetryPolicy(max_wait_s=5, backoff_s=0.01)
    with Client("http://station.test", policy=policy, transport=httpx.MockTransport(handler)) as c:
        assert c.submit(make_ply(100))["id"] == "the-job"
    assert len(keys) == 2
    assert keys[0] == keys[1]


def test_a_full_disk_at_submission_is_waited_out_then_unavailable() -> None:
    """507 insufficient-storage with Retry-After refuses an upload before any job exists;
    `scanclean submit` took it for a failed job (exit 5) at once. Now it is retried like a
    503, and a disk that stays full past max_wait is "unavailable" (exit 4)."""
    from scanclean._submit import EXIT_UNAVAILABLE, exit_status

    calls = 0
    full_for = 2

    def handler(request: httpx.Request) -> httpx.Response:
        nonlocal calls
        calls += 1
        if calls <= full_for:
            return _refusal(507, "insufficient-storage")
        return httpx.Response(202, json={"id": "the-job", "status": "queued"})

    policy = RetryPolicy(max_wait_s=2, backoff_s=0.01)
    with Client("http://station.test", policy=policy, transport=httpx.MockTransport(handler)) as c:
        assert c.submit(make_ply(100))["id"] == "the-job"
        assert calls == 3
        calls, full_for = 0, 10**9
        with pytest.raises(RemoteError) as info:
            c.submit(make_ply(100))
    assert info.value.kind == "unavailable"
    assert "insufficient-storage" in str(info.value)
    assert exit_status(info.value) == EXIT_UNAVAILABLE


# ------------------------------------------------------------------------- streamed results

MiB = 1 << 20


_CYCLE = bytes(range(251)) * (MiB // 251 + 2)


def _pattern(start: int, stop: int) -> bytes:
    """Bytes ``start:stop`` of a result that is not the same in any two MiB: byte i is
    (i + i // MiB) mod 251 (made without a temporary larger than the bytes asked for)."""
    parts = []
    for block in range(start // MiB, (stop - 1) // MiB + 1 if stop > start else 0):
        lo, hi = max(start, block * MiB), min(stop, (block + 1) * MiB)
        offset = (lo + block) % 251
        parts.append(_CYCLE[offset : offset + hi - lo])
    return b"".join(parts)


class _Pattern(httpx.SyncByteStream, httpx.AsyncByteStream):
    """Bytes ``start:stop`` of :func:`_pattern`, made a MiB at a time as they are sent; broken
    off (ReadError) after ``cut`` bytes."""

    def __init__(self, start: int, stop: int, cut: int | None = None) -> None:
        self.start, self.stop, self.cut = start, stop, cut

    def __iter__(self) -> Iterator[bytes]:
        end = self.stop if self.cut is None else self.start + self.cut
        for at in range(self.start, end, MiB):
            yield _pattern(at, min(at + MiB, end))
        if self.cut is not None:
            raise httpx.ReadError("connection reset mid-body (injected)")

    async def __aiter__(self) -> AsyncIterator[bytes]:
        for chunk in self:
            yield chunk


def _result_service(
    size: int, cuts: list[int | None], asked: list[str | None], *, ranges: bool = True
) -> httpx.MockTransport:
    """A service with one succeeded job whose result is ``size`` bytes of :func:`_pattern`,
    answering ``Range: bytes=a-`` (when ``ranges``); the n-th answer is broken off after
    ``cuts[n]`` bytes (the last entry for every later one). ``asked`` gets each Range."""
    etag = '"r1"'

    def handler(request: httpx.Request) -> httpx.Response:
        path = request.url.path
        if request.method == "POST":
            return httpx.Response(202, json={"id": "j", "status": "queued"})
        if path == "/v1/jobs/j":
            return httpx.Response(200, json={"id": "j", "status": "succeeded"})
        if path == "/v1/jobs/j/labels":
            buffer = io.BytesIO()
            np.save(buffer, np.zeros(5, np.uint8))
            return httpx.Response(200, content=buffer.getvalue())
        asked.append(request.headers.get("range"))
        cut = cuts[min(len(asked) - 1, len(cuts) - 1)]
        headers = {"accept-ranges": "bytes", "etag": etag} if ranges else {}
        start = 0
        if ranges and request.headers.get("if-range") == etag:
            start = int(request.headers["range"].removeprefix("bytes=").rstrip("-"))
        headers["content-length"] = str(size - start)
        if start:
            headers["content-range"] = f"bytes {start}-{size - 1}/{size}"
        return httpx.Response(
            206 if start else 200, headers=headers, stream=_Pattern(start, size, cut)
        )

    return httpx.MockTransport(handler)


def _peak_bytes(call: Any) -> int:
    """The most memory Python held at once (tracemalloc) while ``call()`` ran."""
    import tracemalloc

    tracemalloc.start()
    try:
        call()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_saved_result_streams_to_its_file_and_resumes_where_it_was_cut(
    tmp_path: Path,
) -> None:
    """save_result writes the body as it comes: a 48 MiB result cut after 20 MiB, then
    resumed with Range, ends byte for byte in the file while Python holds under 6 MiB at
    once; result() holds it all (the same measure sees it)."""
    size, asked = 48 * MiB, []
    transport = _result_service(size, [20 * MiB, None], asked)
    target = tmp_path / "out" / "clean.ply"
    target.parent.mkdir()
    with Client("http://station.test", policy=FAST, transport=transport) as c:
        peak = _peak_bytes(lambda: c.save_result("j", target))
        assert asked == [None, f"bytes={20 * MiB}-"]
        assert peak < 6 * MiB, f"{peak / MiB:.1f} MiB held while saving"
        with target.open("rb") as saved:
            for at in range(0, size, 8 * MiB):
                assert saved.read(8 * MiB) == _pattern(at, min(at + 8 * MiB, size)), at
        assert [p.name for p in target.parent.iterdir()] == ["clean.ply"]  # no temporary left
        held: list[bytes] = []
        assert _peak_bytes(lambda: held.append(c.result("j"))) > size
    assert len(held[0]) == size


def test_an_interrupted_download_never_leaves_a_half_file(tmp_path: Path) -> None:
    """A result whose every answer breaks off (no ranges, so each starts over) until the
    client gives up: the output is left as it was (or never made), with no temporary file
    beside it, through save_result and through denoise(output=...) (scanclean submit)."""
    policy = RetryPolicy(max_wait_s=0.5, backoff_s=0.05, max_backoff_s=0.1, poll_s=0.01)
    kept, new = tmp_path / "kept.ply", tmp_path / "new.ply"
    kept.write_bytes(b"the last run's result")
    asked: list[str | None] = []
    transport = _result_service(8 * MiB, [3 * MiB], asked, ranges=False)
    with Client("http://station.test", policy=policy, transport=transport) as c:
        with pytest.raises(RemoteError, match="gave up after waiting"):
            c.save_result("j", kept)
        assert len(asked) > 1
        assert set(asked) == {None}  # nothing to resume from without ranges
        with pytest.raises(RemoteError, match="gave up after waiting"):
            c.denoise(make_ply(100), output=new)
    assert kept.read_bytes() == b"the last run's result"
    assert not new.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["kept.ply"]


def test_the_async_client_saves_and_resumes_a_result_too(tmp_path: Path) -> None:
    asked: list[str | None] = []
    transport = _result_service(5 * MiB, [2 * MiB, None], asked)

    async def main() -> None:
        async with AsyncClient("http://station.test", policy=FAST, transport=transport) as c:
            await c.save_result("j", tmp_path / "clean.ply")

    asyncio.run(main())
    assert asked == [None, f"bytes={2 * MiB}-"]
    assert (tmp_path / "clean.ply").read_bytes() == _pattern(0, 5 * MiB)
    assert [p.name for p in tmp_path.iterdir()] == ["clean.ply"]


class _SlowDisk:
    """A file whose writes take :attr:`WRITE_S` each (a slow or busy disk), recording the
    thread of each write."""

    WRITE_S = 0.2

    def __init__(self, file: Any, threads: dict[str, set[int]]) -> None:
        self._file, self._threads = file, threads

    def write(self, data: bytes) -> int:
        self._threads["write"].add(threading.get_ident())
        time.sleep(self.WRITE_S)
        written: int = self._file.write(data)
        return written

    def __getattr__(self, name: str) -> Any:
        return getattr(self._file, name)


def test_the_async_client_writes_a_result_off_the_event_loop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """AsyncClient wrote each chunk of a saved result from the event loop, and opened and
    renamed its file there: on a disk taking 0.2 s a write, every other task on the loop
    (another scan's upload, its progress) stood still for 0.2 s a MiB. Now the file is
    opened, written and renamed in other threads, and a ticker task on the loop keeps
    ticking while 4 MiB are saved (0.8 s of writes)."""
    import scanclean._files

    transport = _result_service(4 * MiB, [None], [])
    threads: dict[str, set[int]] = {"open": set(), "write": set(), "rename": set()}
    real_output_file, real_replace = scanclean._files.output_file, os.replace

    @contextlib.contextmanager
    def slow_output_file(path: Path) -> Iterator[Any]:
        threads["open"].add(threading.get_ident())
        with real_output_file(path) as file:
            yield _SlowDisk(file, threads)

    def replace(src: Any, dst: Any) -> None:
        threads["rename"].add(threading.get_ident())
        real_replace(src, dst)

    monkeypatch.setattr(scanclean._files, "output_file", slow_output_file)
    monkeypatch.setattr(scanclean._files.os, "replace", replace)

    async def main() -> tuple[int, float]:
        stop, ticks = asyncio.Event(), []

        async def ticker() -> None:
            while not stop.is_set():
                ticks.append(time.monotonic())
                await asyncio.sleep(0.005)

        ticking = asyncio.create_task(ticker())
        await asyncio.sleep(0)  # it ticks once
        async with AsyncClient("http://station.test", policy=FAST, transport=transport) as c:
            start = time.monotonic()
            await c.save_result("j", tmp_path / "clean.ply")
            end = time.monotonic()
        stop.set()
        await ticking
        marks = [start, *(t for t in ticks if start < t < end), end]
        return threading.get_ident(), max(b - a for a, b in itertools.pairwise(marks))

    loop_thread, longest_gap = asyncio.run(main())
    assert (tmp_path / "clean.ply").read_bytes() == _pattern(0, 4 * MiB)
    assert [p.name for p in tmp_path.iterdir()] == ["clean.ply"]
    assert {what: loop_thread in seen for what, seen in threads.items()} == {
        "open": False, "write": False, "rename": False,
    }, "ran in the event loop's thread"  # fmt: skip
    assert all(threads.values())
    assert longest_gap < _SlowDisk.WRITE_S / 2, f"the loop stood still for {longest_gap:.2f} s"


def test_a_cancelled_async_download_leaves_no_temporary_file(tmp_path: Path) -> None:
    """A save_result task cancelled mid-body (Ctrl-C in scanclean submit) removes the
    temporary file it was writing, now that the file is opened and written in threads; the
    output is left as it was."""

    class Trickle(httpx.AsyncByteStream):
        async def __aiter__(self) -> AsyncIterator[bytes]:
            for _ in range(100):
                yield b"x" * 1000
                await asyncio.sleep(0.05)

    def handler(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, headers={"content-length": "100000"}, stream=Trickle())

    kept = tmp_path / "clean.ply"
    kept.write_bytes(b"the last run's result")

    async def main() -> None:
        transport = httpx.MockTransport(handler)
        async with AsyncClient("http://station.test", policy=FAST, transport=transport) as c:
            saving = asyncio.create_task(c.save_result("j", kept))
            while len(list(tmp_path.iterdir())) < 2:  # the temporary file beside it
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.1)
            saving.cancel()
            with pytest.raises(asyncio.CancelledError):
                await saving

    asyncio.run(main())
    assert [p.name for p in tmp_path.iterdir()] == ["clean.ply"]
    assert kept.read_bytes() == b"the last run's result"


def test_denoise_with_an_output_saves_the_result_there(tmp_path: Path) -> None:
    asked: list[str | None] = []
    transport = _result_service(3 * MiB + 5, [MiB, None], asked)
    with Client("http://station.test", policy=FAST, transport=transport) as c:
        outcome = c.denoise(make_ply(100), output=tmp_path / "clean.ply")
    assert outcome.result == b""
    assert outcome.labels is not None
    assert outcome.labels.shape == (5,)
    assert (tmp_path / "clean.ply").read_bytes() == _pattern(0, 3 * MiB + 5)
    assert asked == [None, f"bytes={MiB}-"]


class _CountingUploads(httpx.AsyncBaseTransport):
    """``service`` (a mock), but for ``POST /v1/jobs``, whose body is parsed as it comes (the
    multipart parser the service uses), never held: the scan part's bytes and sha256 of each
    upload go to ``uploads``. The first upload is answered 503 (retried), the next 202."""

    def __init__(self, service: httpx.MockTransport, uploads: list[tuple[int, str]]) -> None:
        self.service, self.uploads = service, uploads

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if request.method != "POST":
            return await self.service.handle_async_request(request)
        from python_multipart.multipart import MultipartParser, parse_options_header

        _, options = parse_options_header(request.headers["content-type"])
        digest, names, size, received = hashlib.sha256(), [], [0], 0

        def on_header_value(data: bytes, start: int, end: int) -> None:
            names.append(data[start:end].decode())

        def on_part_data(data: bytes, start: int, end: int) -> None:
            if 'name="scan"' in " ".join(names):
                digest.update(data[start:end])
                size[0] += end - start

        parser = MultipartParser(
            options[b"boundary"],
            {"on_header_value": on_header_value, "on_part_data": on_part_data,
             "on_part_end": lambda: names.clear()},
        )  # fmt: skip
        assert isinstance(request.stream, httpx.AsyncByteStream)
        async for chunk in request.stream:
            received += len(chunk)
            parser.write(chunk)
        parser.finalize()
        assert received == int(request.headers["content-length"])
        self.uploads.append((size[0], digest.hexdigest()))
        if len(self.uploads) == 1:
            problem = {"type": "/problems/overloaded", "status": 503, "detail": "busy"}
            return httpx.Response(503, json=problem, headers={"retry-after": "0"})
        return httpx.Response(202, json={"id": "j", "status": "queued"})


def test_submit_streams_the_scan_from_its_file_and_again_for_a_retry(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """scanclean submit read the scan into memory and httpx sent those bytes: a 48 MiB scan
    was held whole (at least once more inside a real connection; 320 MB of RSS over its
    baseline for a 112 MB scan on a real server). Now the upload reads the file as it is
    sent: under 6 MiB held at once (the same bound as a streamed result), and a retried
    upload (503 first) sends the file whole again, byte for byte."""
    import scanclean.client

    uploads: list[tuple[int, str]] = []
    transport = _CountingUploads(_result_service(MiB, [None], []), uploads)

    class OnTheMock(scanclean.client.AsyncClient):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs, transport=transport)

    monkeypatch.setattr(scanclean.client, "AsyncClient", OnTheMock)
    scan, out = tmp_path / "scan.ply", tmp_path / "clean.ply"
    with scan.open("wb") as file:
        for at in range(0, 48 * MiB, 8 * MiB):
            file.write(_pattern(at, at + 8 * MiB))
    expected = (48 * MiB, hashlib.sha256(scan.read_bytes()).hexdigest())
    codes: list[int] = []
    argv = ["submit", str(scan), "--server", "http://station.test", "-o", str(out), "-q"]
    peak = _peak_bytes(lambda: codes.append(main(argv)))
    assert codes == [0], capsys.readouterr().err
    assert uploads == [expected, expected]
    assert peak < 6 * MiB, f"{peak / MiB:.1f} MiB held"


def test_a_scan_that_changes_size_while_it_is_sent_is_said_so(tmp_path: Path) -> None:
    """The upload declares the file's length when it begins: a file that is shorter or longer
    by the time it is read is an error naming it, not a body of another length."""
    scan = tmp_path / "scan.ply"
    for changed in (make_ply(100)[:50], make_ply(100) + b"more rows"):
        scan.write_bytes(make_ply(100))
        with Client("http://station.test", policy=FAST) as c:
            flow = c._submit_flow(scan, None, None, "k")
            request = next(flow)  # built, its length declared: nothing sent yet
            assert isinstance(request, httpx.Request)
            scan.write_bytes(changed)
            with pytest.raises(OSError, match="changed size while it was being sent") as info:
                request.read()
            flow.close()
        assert info.value.filename == str(scan)


def test_submit_writes_the_servers_result_to_its_output(
    open_server: LiveServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """scanclean submit streams the result to -o (through a temporary file beside it):
    what is there at the end is the server's result, byte for byte, and nothing else is."""
    (scan,) = _scans(tmp_path / "in", [2000])
    out = tmp_path / "out"
    out.mkdir()
    code, said, err = _run(
        capsys, "submit", str(scan), "--server", open_server.url, "-q",
        "-o", str(out / "clean.ply"), "--labels", str(out / "labels.npy"),
    )  # fmt: skip
    assert code == 0, err
    found = re.search(r"\(job ([\w-]+)\)", said)
    assert found is not None, said
    assert sorted(p.name for p in out.iterdir()) == ["clean.ply", "labels.npy"]
    with Client(open_server.url, policy=FAST) as c:
        assert (out / "clean.ply").read_bytes() == c.result(found.group(1))
        assert np.array_equal(np.load(out / "labels.npy"), c.labels(found.group(1)))


def test_submit_holds_no_result_in_memory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """scanclean submit of a scan whose result is 48 MiB, on a mock service: under 6 MiB held
    at once (it held the whole result, twice, before it wrote it), the file as sent."""
    import scanclean.client

    transport = _result_service(48 * MiB, [None], [])

    class OnTheMock(scanclean.client.AsyncClient):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs, transport=transport)

    monkeypatch.setattr(scanclean.client, "AsyncClient", OnTheMock)
    scan, out = tmp_path / "scan.ply", tmp_path / "clean.ply"
    scan.write_bytes(make_ply(100))
    codes: list[int] = []
    argv = ["submit", str(scan), "--server", "http://station.test", "-o", str(out), "-q"]
    peak = _peak_bytes(lambda: codes.append(main(argv)))
    assert codes == [0], capsys.readouterr().err
    assert peak < 6 * MiB, f"{peak / MiB:.1f} MiB held"
    assert out.stat().st_size == 48 * MiB
    with out.open("rb") as saved:
        for at in range(0, 48 * MiB, 8 * MiB):
            assert saved.read(8 * MiB) == _pattern(at, at + 8 * MiB), at
