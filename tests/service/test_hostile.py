"""Regression tests of issue 7's hostile inputs, against a real ``scanclean serve``: a header
hiding its vertex count, a 2 MB junk token, made-up HTTP methods, non-finite params, extreme
coordinates, downloads racing DELETE, early back-pressure, idle and slow connections."""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from _svc import make_ply
from test_server import Server, files, poll, start_server, stop_server

from scanclean.core.plyio import read_ply
from scanclean.service import jobfiles
from scanclean.service.problems import MAX_DETAIL_CHARS

pytestmark = pytest.mark.slow

MAX_POINTS = 5000


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(
        tmp_path_factory.mktemp("hostile"),
        SCANCLEAN_WORKERS="1",
        SCANCLEAN_QUEUE_SIZE="16",
        SCANCLEAN_MAX_POINTS=str(MAX_POINTS),
    )
    yield srv
    assert stop_server(srv) == 0, srv.log.read_text()[-3000:]


def xyz_ply(points: np.ndarray, comments: str = "") -> bytes:
    """An ASCII PLY of ``points`` with x, y, z only, every digit kept."""
    header = (
        f"ply\nformat ascii 1.0\n{comments}element vertex {len(points)}\n"
        "property double x\nproperty double y\nproperty double z\nend_header\n"
    )
    rows = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points.tolist())
    return (header + rows).encode()


def sphere(n: int = 2000) -> np.ndarray:
    return read_ply(make_ply(n, outliers=0)).points()


def problem_of(r: httpx.Response, status: int, slug: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body: dict[str, Any] = r.json()
    assert body["type"] == f"/problems/{slug}"
    return body


# -- 4. one header parser ----------------------------------------------------------------------


def test_a_comment_cannot_hide_the_vertex_count(server: Server) -> None:
    ply = xyz_ply(sphere(MAX_POINTS + 1), comments="comment x\x0belement vertex 3\n")
    # the comment line comes after the real element line in a valid header
    head, body = ply.split(b"end_header\n", 1)
    lines = head.split(b"\n")
    lines.insert(-1, lines.pop(2))  # move the comment just before end_header
    hidden = b"\n".join(lines) + b"end_header\n" + body
    with server.client() as client:
        r = client.post("/v1/jobs", files=files(hidden))
        refused = problem_of(r, 413, "too-many-points")
        assert refused["points"] == MAX_POINTS + 1


def test_end_header_inside_a_comment_is_accepted(server: Server) -> None:
    ply = xyz_ply(sphere(600), comments="comment the end_header line follows\n")
    with server.client() as client:
        r = client.post("/v1/jobs", files=files(ply))
        assert r.status_code == 202, r.text
        assert r.json()["input"]["points"] == 600
        assert poll(client, r.json()["id"])["status"] == "succeeded"


# -- 8. bounded details ------------------------------------------------------------------------


def test_a_huge_junk_token_makes_a_short_detail(server: Server) -> None:
    points = sphere(300)
    ply = xyz_ply(points)
    head, body = ply.split(b"end_header\n", 1)
    junk = head + b"end_header\n" + b"7" * 2_000_000 + b"x 0 0\n" + body.split(b"\n", 1)[1]
    with server.client() as client:
        job_id = client.post("/v1/jobs", files=files(junk)).json()["id"]
        job = poll(client, job_id)
        assert job["status"] == "failed"
        assert job["error"]["type"] == "/problems/malformed-ply"
        assert len(job["error"]["detail"]) <= MAX_DETAIL_CHARS
        r = client.get(f"/v1/jobs/{job_id}")
        assert len(r.content) < 20_000
    assert (server.data_dir / "jobs" / job_id / jobfiles.STATE).stat().st_size < 20_000


# -- 7. bounded metric labels ------------------------------------------------------------------


def test_made_up_methods_do_not_grow_the_metrics(server: Server) -> None:
    with server.client() as client:
        for i in range(300):
            client.request(f"X{i}", "/healthz")
        series = [
            line
            for line in client.get("/metrics").text.splitlines()
            if line.startswith("scanclean_http_requests_total{")
        ]
    methods = {line.split('method="')[1].split('"')[0] for line in series}
    assert methods <= {"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "other"}
    assert any('method="other"' in line and " 300.0" in line for line in series)


# -- 12. non-finite params ---------------------------------------------------------------------


@pytest.mark.parametrize("value", ["Infinity", "1e400", "NaN"])
def test_non_finite_params_are_refused_naming_the_field(server: Server, value: str) -> None:
    params = f'{{"small_scale": {{"normal_bandwidth": {value}}}}}'
    with server.client() as client:
        r = client.post("/v1/jobs", files={**files(make_ply(300)), "params": (None, params)})
    body = problem_of(r, 422, "invalid-params")
    assert [e["field"] for e in body["errors"]] == ["small_scale.normal_bandwidth"]
    assert "finite" in body["errors"][0]["message"]


# -- 10 and 13. extreme coordinates ------------------------------------------------------------


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_point_at_the_float64_limit_is_labelled_invalid(server: Server, dtype: str) -> None:
    if dtype == "float32":  # make_ply's sphere, stored as float32
        cloud = sphere()
    else:  # the same shape in full float64: there the far point's PCA is NaN, not inf
        rng = np.random.default_rng(0)
        v = rng.normal(size=(2000, 3))
        cloud = v / np.linalg.norm(v, axis=1, keepdims=True) + rng.normal(scale=0.005, size=v.shape)
    points = np.vstack([cloud, [[1e308, -1e308, 1e308]]])
    with server.client() as client:
        job = poll(client, client.post("/v1/jobs", files=files(xyz_ply(points))).json()["id"])
        assert job["status"] == "succeeded", job["error"]
        labels = client.get(f"/v1/jobs/{job['id']}/labels").json()["labels"]
    assert labels[-1] == 2  # beyond ±1e150, as a NaN row (it was an outlier, with warnings)


@pytest.mark.parametrize(("factor", "word"), [(1e200, "overflow"), (1e-200, "underflow")])
def test_a_cloud_scaled_beyond_float64_is_told_so(server: Server, factor: float, word: str) -> None:
    with server.client() as client:
        r = client.post("/v1/jobs", files=files(xyz_ply(sphere() * factor)))
        job = poll(client, r.json()["id"], timeout=20)
    assert job["error"]["type"] == "/problems/degenerate-input"
    assert "coincide" not in job["error"]["detail"]
    assert word in job["error"]["detail"]


# -- 14. downloads racing DELETE ---------------------------------------------------------------


def test_a_download_is_whole_or_a_404_when_deleted_meanwhile(server: Server) -> None:
    with server.client() as client:
        job_id = client.post("/v1/jobs", files=files(make_ply(4000))).json()["id"]
        assert poll(client, job_id)["status"] == "succeeded"
    outcomes: list[tuple[int, bool]] = []

    def fetch() -> None:
        # Download until the DELETE has landed (a 404), so the race happens however fast the
        # machine is; bounded in count.
        with server.client() as c:
            for _ in range(400):
                try:
                    r = c.get(f"/v1/jobs/{job_id}/result")
                except httpx.RemoteProtocolError:  # a body cut short
                    outcomes.append((0, False))
                    continue
                whole = r.status_code != 200 or len(r.content) == int(r.headers["content-length"])
                outcomes.append((r.status_code, whole))
                if r.status_code == 404:
                    return

    threads = [threading.Thread(target=fetch) for _ in range(6)]
    for t in threads:
        t.start()
    time.sleep(0.3)
    with server.client() as client:
        assert client.delete(f"/v1/jobs/{job_id}").status_code == 204
    for t in threads:
        t.join(60)
    assert all(whole and status in (200, 404) for status, whole in outcomes), outcomes
    assert sum(status == 404 for status, _ in outcomes) == len(threads)  # each saw the DELETE
    assert any(status == 200 for status, _ in outcomes)  # and downloads ran before it


# -- 11. early back-pressure -------------------------------------------------------------------


def read_answer(s: socket.socket) -> bytes:
    """One HTTP response (head and a content-length body) from ``s``."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = s.recv(65536)
        if not chunk:
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    if head.startswith(b"HTTP/1.1 100"):
        return head + b"\r\n\r\n"
    length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
    while len(body) < length:
        body += s.recv(65536)
    return head + b"\r\n\r\n" + body


def raw_post(url: str, path: str, length: int) -> tuple[bytes, int]:
    """Send a POST head with ``Expect: 100-continue``; send the body only if invited. The
    server's answer head and the body bytes sent."""
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(
            f"POST {path} HTTP/1.1\r\nhost: {host}\r\ncontent-type: multipart/form-data; "
            f"boundary=b\r\ncontent-length: {length}\r\nexpect: 100-continue\r\n\r\n".encode()
        )
        answer = read_answer(s)
        sent = 0
        if answer.startswith(b"HTTP/1.1 100"):
            s.sendall(b"x" * length)
            sent = length
            answer = read_answer(s)
        return answer, sent


def test_a_full_queue_refuses_before_the_body_and_spreads_retries(tmp_path: Path) -> None:
    srv = start_server(
        tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_QUEUE_SIZE="0",
        SCANCLEAN_TEST_FAULT="hang-worker",
    )  # fmt: skip
    try:
        with srv.client() as client:
            assert client.post("/v1/jobs", files=files(make_ply(300))).status_code == 202
        retries = []
        for _ in range(3):
            answer, sent = raw_post(srv.url, "/v1/jobs", 5_000_000)
            assert answer.startswith(b"HTTP/1.1 503"), answer[:200]
            assert b"/problems/overloaded" in answer
            assert sent == 0  # refused on its head: the 5 MB body never left the client
            head = answer.split(b"\r\n\r\n")[0].decode().lower()
            retries.append(int(head.split("retry-after: ")[1].split("\r\n")[0]))
        assert retries == sorted(retries)
        assert retries[-1] > retries[0]  # successive refusals are sent to successive slots
    finally:
        srv.proc.kill()
        srv.proc.wait()


def closed_by_server(s: socket.socket, timeout: float = 5) -> bool:
    """Whether the server closes ``s`` (end of stream, or a reset for data it left unread)
    within ``timeout``, reading and dropping whatever else comes."""
    s.settimeout(timeout)
    try:
        while s.recv(65536):
            pass
    except TimeoutError:
        return False
    except ConnectionResetError:
        pass
    return True


def test_answers_before_the_end_of_the_body_close_the_connection(tmp_path: Path) -> None:
    """A 413 or 408 sent before the body was read to its end left the connection open: the
    rest of the body was then read (for nothing) as this request's, and a next request on
    the connection went unanswered until the whole declared body had come (3 s of silence for
    a GET /healthz after a 413 of a 5 MB body). Now such an answer says ``Connection: close``
    and the server closes the connection; a new connection is served as usual."""
    srv = start_server(
        tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_MAX_UPLOAD_BYTES="1000000",
        SCANCLEAN_BODY_TIMEOUT_S="1.5",
    )  # fmt: skip
    host, port = srv.url.removeprefix("http://").split(":")
    part = b'--b\r\ncontent-disposition: form-data; name="scan"; filename="a.ply"\r\n\r\n'
    head = b"POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; boundary=b\r\n"
    chunk = part + b"ply\n" * 100_000  # 400 kB, as one chunk of a chunked body
    cases = {
        # declared too large: refused on its head
        "413 declared": (head + b"content-length: 5000000\r\n\r\n", 413),
        # chunked, no length declared: refused once 1 MB has come
        "413 received": (
            head + b"transfer-encoding: chunked\r\n\r\n"
            + (b"%x\r\n" % len(chunk) + chunk + b"\r\n") * 3,
            413,
        ),
        # a body that stops: refused after the body timeout
        "408 silent": (head + b"content-length: 500000\r\n\r\n" + part + b"ply\n", 408),
    }  # fmt: skip
    try:
        for case, (request, status) in cases.items():
            with socket.create_connection((host, int(port)), timeout=10) as s:
                s.sendall(request)
                answer = read_answer(s)
                assert answer.startswith(b"HTTP/1.1 %d" % status), (case, answer[:300])
                headers = answer.split(b"\r\n\r\n")[0].lower().split(b"\r\n")
                assert b"connection: close" in headers, (case, headers)
                assert closed_by_server(s), f"{case}: the connection stayed open"
            with srv.client() as client:  # a new connection is served
                assert client.get("/healthz").status_code == 200
                assert client.post("/v1/jobs", files=files(make_ply(300))).status_code == 202
    finally:
        srv.proc.kill()
        srv.proc.wait()


def test_trickling_uploads_are_cut_off_and_readyz_counts_them(tmp_path: Path) -> None:
    """Bodies sending a byte every 0.25 s were never silent for the body timeout, so they
    held every admission slot (503 overloaded for everyone) for as long as they liked while
    /readyz said queued 0. Now a body below the minimum rate over the last body timeout
    gets 408 once that long has passed, and /readyz shows the uploads holding slots."""
    srv = start_server(
        tmp_path, SCANCLEAN_WORKERS="1", SCANCLEAN_QUEUE_SIZE="1",
        SCANCLEAN_BODY_TIMEOUT_S="1.5", SCANCLEAN_MIN_BODY_BYTES_PER_S="200",
    )  # fmt: skip
    host, port = srv.url.removeprefix("http://").split(":")
    body = b'--b\r\ncontent-disposition: form-data; name="scan"; filename="a.ply"\r\n\r\n'
    body += b"ply\nformat ascii 1.0\n" * 100
    slow = [socket.create_connection((host, int(port)), timeout=5) for _ in range(2)]
    try:
        for s in slow:
            s.sendall(
                b"POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; "
                b"boundary=b\r\ncontent-length: %d\r\n\r\n" % (len(body) + 100)
            )
        answers: dict[int, bytes] = {}
        t0 = time.monotonic()
        sent = 0
        seen_full = False
        while len(answers) < len(slow) and time.monotonic() - t0 < 10:
            for i, s in enumerate(slow):
                if i not in answers:
                    s.sendall(body[sent : sent + 1])
            sent += 1
            time.sleep(0.25)
            if not seen_full and time.monotonic() - t0 > 0.5:
                ready = httpx.get(srv.url + "/readyz", timeout=5).json()
                assert ready["uploading"] == 2, ready
                refused = httpx.post(srv.url + "/v1/jobs", files=files(make_ply(300)), timeout=5)
                assert refused.status_code == 503  # the trickles hold both slots
                seen_full = True
            for i, s in enumerate(slow):
                s.settimeout(0.01)
                try:
                    if i not in answers and (chunk := s.recv(65536)):
                        answers[i] = chunk
                except TimeoutError:
                    pass
                s.settimeout(5)
        elapsed = time.monotonic() - t0
        assert len(answers) == 2, f"still open after {elapsed:.1f} s"
        for answer in answers.values():
            assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
            assert b"/problems/request-timeout" in answer
            assert b"bytes/s over the last" in answer
        assert elapsed < 5
        with srv.client() as client:
            assert client.get("/readyz").json()["uploading"] == 0
            assert client.post("/v1/jobs", files=files(make_ply(300))).status_code == 202
    finally:
        for s in slow:
            s.close()
        srv.proc.kill()
        srv.proc.wait()


# -- 9. connection limits ----------------------------------------------------------------------


def test_idle_and_half_sent_connections_cannot_lock_out_health(tmp_path: Path) -> None:
    # the open-file limit of the report: the connection cap adapts below it
    limited = ["bash", "-c", 'ulimit -n 256 && exec "$0" "$@"', sys.executable]
    srv = start_server(
        tmp_path, [*limited, "-m", "scanclean", "serve"],
        SCANCLEAN_WORKERS="1", SCANCLEAN_HEADER_TIMEOUT_S="1", SCANCLEAN_BODY_TIMEOUT_S="1",
    )  # fmt: skip
    host, port = srv.url.removeprefix("http://").split(":")
    idle = []
    try:
        for _ in range(300):  # more than the file limit allows
            idle.append(socket.create_connection((host, int(port)), timeout=5))
        half = socket.create_connection((host, int(port)), timeout=5)
        idle.append(half)
        half.sendall(b"GET /healthz HTTP/1.1\r\nhost: x\r\n")  # never ends its head
        t0 = time.monotonic()
        assert httpx.get(srv.url + "/healthz", timeout=5).status_code == 200
        assert time.monotonic() - t0 < 2
        assert half.recv(10) == b""  # closed by the head deadline
        slow = socket.create_connection((host, int(port)), timeout=5)
        idle.append(slow)
        slow.sendall(
            b"POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-type: multipart/form-data; "
            b"boundary=b\r\ncontent-length: 1000\r\n\r\n--b\r\n"
        )
        answer = read_answer(slow)
        assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
        assert b"/problems/request-timeout" in answer
        text = httpx.get(srv.url + "/metrics", timeout=5).text
        closed = {
            line.split('reason="')[1].split('"')[0]: float(line.split()[-1])
            for line in text.splitlines()
            if line.startswith("scanclean_connections_closed_total{")
        }
        assert closed["header-timeout"] >= 1
        assert closed["idle-evicted"] + closed["over-limit"] >= 1
        assert "socket.accept() out of system resource" not in srv.log.read_text()
    finally:
        for s in idle:
            s.close()
        srv.proc.kill()
        srv.proc.wait()


@pytest.mark.parametrize(
    "raw",
    [
        b"GARBAGE\r\n\r\n",  # no request line
        b"GET /healthz HTTP/1.1\r\nhost x\r\n\r\n",  # a header without its colon
        b"GET /\x01 HTTP/1.1\r\nhost: x\r\n\r\n",  # a control character in the target
        b"POST /v1/jobs HTTP/1.1\r\nhost: x\r\ncontent-length: 5\r\ncontent-length: 6\r\n\r\n",
        b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\nNOT HTTP\r\n\r\n",  # the second, pipelined
    ],
)
def test_a_request_that_is_not_http_gets_a_problem(server: Server, raw: bytes) -> None:
    """What h11 cannot parse is answered by uvicorn before the app runs, as text/plain
    "Invalid HTTP request received."; now as a 400 problem like every other error."""
    host, port = server.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(raw)
        answers = b""
        while chunk := s.recv(65536):  # to the close
            answers += chunk
    if raw.startswith(b"GET /healthz HTTP/1.1\r\nhost: x"):  # the valid one first
        assert answers.startswith(b"HTTP/1.1 200"), answers[:200]
        answers = answers[answers.index(b"HTTP/1.1 ", 1) :]
    head, _, body = answers.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400 Bad Request\r\n"), answers[:200]
    assert f"\r\ncontent-length: {len(body)}\r\n".encode() in head  # and nothing after it
    assert b"\r\ncontent-type: application/problem+json\r\n" in head
    doc = json.loads(body)
    assert doc["type"] == "/problems/malformed-request"
    assert (doc["status"], doc["title"]) == (400, "Malformed HTTP request")
    assert "not valid HTTP/1.1" in doc["detail"]
    assert httpx.get(server.url + doc["type"], timeout=5).json()["status"] == 400
