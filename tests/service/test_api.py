"""In-process API tests (httpx over ASGI, lifespan running, one real worker process)."""

from __future__ import annotations

import asyncio
import gzip
import io
import json
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any
from urllib.parse import unquote

import httpx
import numpy as np
import pytest
from _svc import (
    assert_problem,
    make_ply,
    running_app,
    settings_for,
    upload,
    wait_finished,
)
from fastapi import FastAPI
from fastapi.routing import APIRoute

from scanclean.core.params import DenoiseParams
from scanclean.core.plyio import read_ply
from scanclean.service.app import create_app
from scanclean.service.jobs import new_job_id
from scanclean.service.problems import MAX_DETAIL_CHARS

pytestmark = pytest.mark.anyio


@pytest.fixture(scope="module")
async def api(
    tmp_path_factory: pytest.TempPathFactory,
) -> AsyncIterator[tuple[FastAPI, httpx.AsyncClient]]:
    settings = settings_for(tmp_path_factory.mktemp("api"))
    async with running_app(settings) as pair:
        yield pair


@pytest.fixture
def client(api: tuple[FastAPI, httpx.AsyncClient]) -> httpx.AsyncClient:
    return api[1]


@pytest.fixture
def data_dir(api: tuple[FastAPI, httpx.AsyncClient]) -> Path:
    path: Path = api[0].state.settings.data_dir
    return path


@pytest.fixture(scope="module")
async def done_job(api: tuple[FastAPI, httpx.AsyncClient]) -> dict[str, Any]:
    """One succeeded job on the default sphere, shared by the read-only tests."""
    client = api[1]
    r = await client.post("/v1/jobs", files=upload(make_ply(), name="sphere.ply"))
    assert r.status_code == 202, r.text
    return await wait_finished(client, r.json()["id"])  # type: ignore[no-any-return]


def job_folders(data_dir: Path) -> set[str]:
    return {p.name for p in (data_dir / "jobs").iterdir()}


async def test_create_returns_queued_job_with_location(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/jobs", files=upload(make_ply(seed=1), name="a.ply"))
    assert r.status_code == 202
    body = r.json()
    assert r.headers["location"] == f"/v1/jobs/{body['id']}"
    assert body["status"] in ("queued", "running")
    assert body["input"] == {
        "filename": "a.ply",
        "bytes": len(make_ply(seed=1)),
        "format": "ply",
        "points": 410,
    }
    assert body["params"] == DenoiseParams().model_dump(mode="json")
    assert body["links"]["result"] == f"/v1/jobs/{body['id']}/result"
    assert len(body["id"]) == 22
    await wait_finished(client, body["id"])


async def test_succeeded_job_reports_stats_and_resolved_params(done_job: dict[str, Any]) -> None:
    assert done_job["status"] == "succeeded", done_job
    counts = done_job["stats"]["counts"]
    assert counts["input"] == 410
    assert counts["kept"] + counts["outlier"] + counts["invalid"] == 410
    assert counts["outlier"] >= 5  # the far-off points
    assert done_job["stats"]["output_points"] == counts["kept"]
    assert done_job["stats"]["timings_ms"]["total"] > 0
    assert done_job["stats"]["peak_rss_bytes"] > 10_000_000
    assert done_job["resolved_params"]["scale"]["spacing"] > 0
    assert done_job["resolved_params"]["large_scale"]["radius"] > 0
    assert done_job["progress"] == {"stage": "done", "fraction": 1.0}
    assert done_job["started_at"] <= done_job["finished_at"]
    assert done_job["error"] is None


async def test_head_answers_like_get_without_a_body(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    """HEAD wherever GET is served (it was 405 everywhere, `curl -I` included)."""
    for path in ("/healthz", f"/v1/jobs/{done_job['id']}", f"/v1/jobs/{done_job['id']}/result"):
        get, head = await client.get(path), await client.head(path)
        assert (head.status_code, head.content) == (200, b""), path
        assert head.headers["content-type"] == get.headers["content-type"]
        assert int(head.headers["content-length"]) == len(get.content), path
    missing = await client.head("/v1/jobs/nope")
    assert (missing.status_code, missing.content) == (404, b"")
    assert missing.headers["content-type"].startswith("application/problem+json")
    assert (await client.head("/metrics")).status_code == 200
    text = (await client.get("/metrics")).text
    assert 'method="HEAD",route="/v1/jobs/{job_id}/result",status="200"' in text


async def test_a_trailing_slash_reaches_the_same_route(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    """`/v1/jobs/` is `/v1/jobs` (it was a bodiless 307, which `curl -fsS -o` without `-L`
    took for success: exit 0 and an empty output file)."""
    r = await client.post("/v1/jobs/", files=upload(make_ply(), name="slash.ply"))
    assert r.status_code == 202, r.text
    assert (await wait_finished(client, r.json()["id"]))["status"] == "succeeded"
    job = await client.get(f"/v1/jobs/{done_job['id']}/")
    assert (job.status_code, job.json()["id"]) == (200, done_job["id"])
    result = await client.get(f"/v1/jobs/{done_job['id']}/result/")
    assert result.content == (await client.get(f"/v1/jobs/{done_job['id']}/result")).content
    missing = await client.get("/v1/jobs/nope/")
    assert_problem(missing, 404, "unknown-job")
    text = (await client.get("/metrics")).text
    assert 'route="/v1/jobs/{job_id}/result",status="200"' in text


async def test_a_renamed_output_property_is_named_in_the_job(client: httpx.AsyncClient) -> None:
    """A requested name the scan already has is written as <name>_1; the job says so (the
    station could not learn it: only the library's Result.output_names had it)."""
    params = {"output": {"label_name": "intensity"}}  # the test scan's own property
    r = await client.post("/v1/jobs", files=upload(make_ply(), params))
    job = await wait_finished(client, r.json()["id"])
    names = job["stats"]["output_names"]
    assert names["label"] == ["intensity_1"]
    assert names["reason"] == ["scalar_reason"]
    result = read_ply((await client.get(f"/v1/jobs/{job['id']}/result")).content)
    added = set(result.vertex_property_names) - {"x", "y", "z", "intensity"}
    assert added == {name for role in names.values() for name in role}


async def test_result_keeps_properties_and_matches_labels(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    job_id = done_job["id"]
    r = await client.get(f"/v1/jobs/{job_id}/result")
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/octet-stream"
    assert 'filename="sphere.clean.ply"' in r.headers["content-disposition"]
    cloud = read_ply(r.content)
    assert cloud.vertex_count == done_job["stats"]["counts"]["kept"]
    names = cloud.vertex_property_names
    assert names[:4] == ("x", "y", "z", "intensity")
    assert {"scalar_label", "scalar_source_index", "scalar_segment", "nx"} <= set(names)
    source_index = cloud.vertex_property("scalar_source_index")
    # intensity was the input index: kept points keep their own property values
    np.testing.assert_array_equal(cloud.vertex_property("intensity").astype(int), source_index)
    assert set(cloud.vertex_property("scalar_label").tolist()) == {0}
    labels = (await client.get(f"/v1/jobs/{job_id}/labels")).json()
    assert labels["count"] == 410
    assert labels["legend"] == {"kept": 0, "outlier": 1, "invalid": 2}
    arr = np.asarray(labels["labels"])
    assert set(np.flatnonzero(arr == 0).tolist()) == set(source_index.tolist())


async def test_labels_as_npy_by_accept_and_by_query(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{done_job['id']}/labels"
    as_json = (await client.get(url)).json()["labels"]
    by_accept = await client.get(url, headers={"Accept": "application/x-npy"})
    by_query = await client.get(url, params={"format": "npy"})
    for r in (by_accept, by_query):
        assert r.status_code == 200
        assert r.headers["content-type"] == "application/x-npy"
        arr = np.load(io.BytesIO(r.content))
        assert arr.dtype == np.uint8
        assert arr.tolist() == as_json
        assert r.headers["content-disposition"] == 'attachment; filename="sphere.labels.npy"'


@pytest.mark.parametrize(
    ("accept", "media_type"),
    [
        ("application/x-npy;q=0, application/json", "application/json"),
        ("application/x-npy; q=0", "application/json"),  # refused: JSON as for any miss
        ("application/json;q=0.5, application/x-npy", "application/x-npy"),
        ("application/x-npy;q=0.5, application/json;q=0.4", "application/x-npy"),
        ("application/*;q=0.2, application/x-npy;q=0.9", "application/x-npy"),
        ("application/x-npy, */*;q=0.1", "application/x-npy"),
        ("APPLICATION/X-NPY", "application/x-npy"),
        ("application/x-npy, application/json", "application/json"),  # a tie: the default
        ("*/*", "application/json"),
        ("text/html", "application/json"),
        ("application/json;q=0, */*", "application/x-npy"),
        ("application/x-npy;q=nope, application/json;q=0.1", "application/json"),
    ],
)
async def test_labels_honour_the_q_values_of_accept(
    client: httpx.AsyncClient, done_job: dict[str, Any], accept: str, media_type: str
) -> None:
    """Accept is parsed with its q-values, ``*/*`` and ``type/*`` (npy was served whenever
    the header contained ``application/x-npy``, even at ``q=0``)."""
    r = await client.get(f"/v1/jobs/{done_job['id']}/labels", headers={"Accept": accept})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == media_type


async def test_result_serves_one_byte_range_to_resume_a_download(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    url = f"/v1/jobs/{done_job['id']}/result"
    whole = await client.get(url)
    body, size, etag = whole.content, len(whole.content), whole.headers["etag"]
    assert (whole.status_code, whole.headers["accept-ranges"]) == (200, "bytes")
    asked_for = {
        "bytes=0-99": (0, 99),
        "bytes=100-": (100, size - 1),
        "bytes=-50": (size - 50, size - 1),
        f"bytes=10-{10 * size}": (10, size - 1),
    }
    for asked, (first, last) in asked_for.items():
        r = await client.get(url, headers={"Range": asked})
        assert (r.status_code, r.content) == (206, body[first : last + 1]), asked
        assert r.headers["content-range"] == f"bytes {first}-{last}/{size}"
        assert int(r.headers["content-length"]) == last + 1 - first
    for ignored in ("bytes=0-1,5-6", "bytes=9-3", "lines=1-2", "bytes=-"):
        r = await client.get(url, headers={"Range": ignored})
        assert (r.status_code, r.content) == (200, body), ignored
    resumed = await client.get(url, headers={"Range": "bytes=7-", "If-Range": etag})
    assert (resumed.status_code, resumed.content) == (206, body[7:])
    changed = await client.get(url, headers={"Range": "bytes=7-", "If-Range": '"other"'})
    assert (changed.status_code, changed.content) == (200, body)
    for beyond in (f"bytes={size}-", "bytes=-0"):
        r = await client.get(url, headers={"Range": beyond})
        problem = assert_problem(r, 416, "range-not-satisfiable")
        assert problem["job_id"] == done_job["id"]
        assert r.headers["content-range"] == f"bytes */{size}"


async def test_a_range_with_a_huge_number_is_no_server_error(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    """Numbers of more than 4,300 digits made int() raise (Python's digit limit): 500
    internal-error. Such a position lies past any file's end: a last byte is capped at the
    end, a first byte is unsatisfiable (416), and a last byte before the first is ignored."""
    url = f"/v1/jobs/{done_job['id']}/result"
    body = (await client.get(url)).content
    size = len(body)
    huge, huger = "9" * 4301, "1" * 5000
    for whole in (f"bytes=0-{huge}", f"bytes=-{huger}", f"bytes=000-{huge}"):
        r = await client.get(url, headers={"Range": whole})
        assert (r.status_code, r.content) == (206, body), whole
        assert r.headers["content-range"] == f"bytes 0-{size - 1}/{size}"
    for beyond in (f"bytes={huger}-", f"bytes={huge}-{huger}"):
        r = await client.get(url, headers={"Range": beyond})
        assert_problem(r, 416, "range-not-satisfiable")
    r = await client.get(url, headers={"Range": f"bytes={huger}-{huge}"})
    assert (r.status_code, r.content) == (200, body)


async def test_params_are_used(client: httpx.AsyncClient) -> None:
    params = {"output": {"removed": "keep", "encoding": "binary_little_endian"}}
    r = await client.post("/v1/jobs", files=upload(make_ply(seed=2), params))
    assert r.status_code == 202, r.text
    assert r.json()["params"]["output"]["removed"] == "keep"
    job = await wait_finished(client, r.json()["id"])
    assert job["status"] == "succeeded"
    assert job["resolved_params"]["output"]["removed"] == "keep"
    cloud = read_ply((await client.get(f"/v1/jobs/{job['id']}/result")).content)
    assert cloud.vertex_count == 410
    assert cloud.encoding == "binary_little_endian"


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"large_scale": {"clusters": 9}}, "large_scale.clusters"),
        ({"small_scale": {"k": 1}}, "small_scale.k"),
        ({"nope": 1}, "nope"),
        ({"output": {"encoding": "utf8"}}, "output.encoding"),
        # Named alike: refused here, not by the job's worker after the queue (it was 202).
        ({"output": {"label_name": "foo", "reason_name": "foo"}}, "output"),
        ("{not json", "(root)"),
        ("[1, 2]", "(root)"),
    ],
)
async def test_invalid_params_name_the_field(
    client: httpx.AsyncClient, data_dir: Path, params: Any, field: str
) -> None:
    before = job_folders(data_dir)
    r = await client.post("/v1/jobs", files=upload(make_ply(), params))
    body = assert_problem(r, 422, "invalid-params")
    assert [e["field"] for e in body["errors"]] == [field]
    assert all(e["message"] and e["type"] for e in body["errors"])
    # the detail says what is wrong, not only where (it was "invalid params: (root)")
    error = body["errors"][0]
    assert f"{field}: {error['message']}" in body["detail"]
    assert job_folders(data_dir) == before
    assert list((data_dir / "tmp").iterdir()) == []


async def test_blank_params_mean_defaults(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/jobs", files=upload(make_ply(seed=3), "  "))
    assert r.status_code == 202
    assert r.json()["params"] == DenoiseParams().model_dump(mode="json")
    await wait_finished(client, r.json()["id"])


@pytest.mark.parametrize(
    ("ply", "line"),
    [
        (b"ply\nformat ascii 1.0\nelement vertex many\nend_header\n", 3),
        (b"ply\nformat utf16 1.0\nelement vertex 3\nend_header\n", 2),
    ],
)
async def test_malformed_header_is_refused_at_upload(
    client: httpx.AsyncClient, data_dir: Path, ply: bytes, line: int
) -> None:
    before = job_folders(data_dir)
    body = assert_problem(await client.post("/v1/jobs", files=upload(ply)), 422, "malformed-ply")
    assert body["line"] == line
    assert job_folders(data_dir) == before


async def test_no_known_format_is_refused_at_upload(
    client: httpx.AsyncClient, data_dir: Path
) -> None:
    before = job_folders(data_dir)
    r = await client.post("/v1/jobs", files=upload(b"hello world\n"))
    body = assert_problem(r, 415, "unsupported-format")
    assert "b'hello world\\n'" in body["detail"]  # what was seen
    assert job_folders(data_dir) == before


async def test_header_without_vertex_element(client: httpx.AsyncClient) -> None:
    ply = b"ply\nformat ascii 1.0\nelement face 0\nend_header\n"
    body = assert_problem(await client.post("/v1/jobs", files=upload(ply)), 422, "malformed-ply")
    # the core's header parser (shared with the worker) names the line it reached
    assert "no 'vertex' element" in body["detail"]
    assert body["line"] == 4


async def test_malformed_body_fails_the_job_with_location(client: httpx.AsyncClient) -> None:
    truncated = make_ply()[:-2000]
    r = await client.post("/v1/jobs", files=upload(truncated))
    assert r.status_code == 202
    job = await wait_finished(client, r.json()["id"])
    assert job["status"] == "failed"
    err = job["error"]
    assert err["type"] == "/problems/malformed-ply"
    assert err["job_id"] == job["id"]
    assert err.get("element") == "vertex" or "line" in err
    body = assert_problem(await client.get(f"/v1/jobs/{job['id']}/result"), 409, "job-failed")
    assert body["job_id"] == job["id"]
    assert body["job_error"]["type"] == "/problems/malformed-ply"
    assert_problem(await client.get(f"/v1/jobs/{job['id']}/labels"), 409, "job-failed")


async def test_degenerate_cloud_fails_the_job(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/jobs", files=upload(make_ply(2, outliers=0)))
    job = await wait_finished(client, r.json()["id"])
    assert job["status"] == "failed"
    assert job["error"]["type"] == "/problems/degenerate-input"
    assert job["error"]["n_points"] == 2


async def test_too_many_points_by_header(client: httpx.AsyncClient, data_dir: Path) -> None:
    ply = (
        b"ply\nformat ascii 1.0\nelement vertex 20001\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    before = job_folders(data_dir)
    body = assert_problem(await client.post("/v1/jobs", files=upload(ply)), 413, "too-many-points")
    assert body["points"] == 20001
    assert body["limit"] == 20000
    assert job_folders(data_dir) == before


async def test_too_large_by_content_length(client: httpx.AsyncClient, data_dir: Path) -> None:
    big = b"ply\n" + b"0" * 1_100_000
    body = assert_problem(await client.post("/v1/jobs", files=upload(big)), 413, "upload-too-large")
    assert body["limit"] == 1_000_000
    assert list((data_dir / "tmp").iterdir()) == []


async def test_too_large_while_reading_chunked(client: httpx.AsyncClient, data_dir: Path) -> None:
    boundary = "b0undary"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="scan"; filename="x.ply"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    sent = 0

    async def body() -> AsyncIterator[bytes]:
        nonlocal sent
        yield head
        for _ in range(40):  # 40 × 64 KiB > 1 MB cap
            sent += 1
            yield b"0" * 65536

    r = await client.post(
        "/v1/jobs",
        content=body(),
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    assert "content-length" not in r.request.headers
    assert_problem(r, 413, "upload-too-large")
    assert list((data_dir / "tmp").iterdir()) == []


async def test_not_multipart_is_415(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/jobs", json={"scan": "x"})
    assert_problem(r, 415, "unsupported-media-type")


async def test_a_compressed_body_is_415_naming_the_encoding(
    client: httpx.AsyncClient, data_dir: Path
) -> None:
    """A gzipped multipart body (``Content-Encoding: gzip``) was read as it came and refused
    as "malformed multipart body: No boundary found" (422)."""
    plain = httpx.Request("POST", "http://test/v1/jobs", files=upload(make_ply()))
    r = await client.post(
        "/v1/jobs",
        content=gzip.compress(plain.read()),
        headers={
            "Content-Type": plain.headers["content-type"],
            "Content-Encoding": "gzip",
        },
    )
    body = assert_problem(r, 415, "unsupported-media-type")
    assert "Content-Encoding 'gzip' is not supported" in body["detail"]
    assert list((data_dir / "tmp").iterdir()) == []


@pytest.mark.parametrize(
    ("sent", "kept"), [("..", None), (" . ", None), ("a/b/.scan.ply.", "scan.ply")]
)
async def test_an_upload_name_loses_its_path_and_end_dots(
    client: httpx.AsyncClient, sent: str, kept: str | None
) -> None:
    """The name becomes the download's (``<stem>.clean.ply``): ".." gave "...clean.ply"."""
    r = await client.post("/v1/jobs", files=upload(make_ply(), name=sent))
    assert r.status_code == 202, r.text
    assert r.json()["input"]["filename"] == kept


def raw_upload(filename: bytes, ply: bytes) -> tuple[bytes, dict[str, str]]:
    """A multipart body whose scan part names ``filename`` byte for byte (httpx escapes some
    characters of a name), and its headers."""
    boundary = b"n4me-b0undary"
    body = (
        b"--" + boundary + b'\r\nContent-Disposition: form-data; name="scan"; filename="'
        + filename + b'"\r\nContent-Type: application/octet-stream\r\n\r\n' + ply
        + b"\r\n--" + boundary + b"--\r\n"
    )  # fmt: skip
    return body, {"Content-Type": f"multipart/form-data; boundary={boundary.decode()}"}


@pytest.mark.parametrize(
    ("sent", "kept"),
    [
        (b"..\\..\\win.ply", "win.ply"),
        (b"C:\\scans\\site 4.ply", "site 4.ply"),
        (b"a/b\\..", None),
        (b"nul\x00byte\x07\x7f.ply", "nulbyte.ply"),
        ("tab\tline\u2028bidi\u202e.ply".encode(), "tablinebidi.ply"),
        (b"A" * 1000 + b".ply", "A" * 251 + ".ply"),  # cut before the extension
        ("é".encode() * 200, "é" * 127),  # 254 bytes: a character is not cut in two
        ("é".encode() * 200 + b".las", "é" * 125 + ".las"),
    ],
)
async def test_an_upload_name_loses_separators_controls_and_excess_bytes(
    client: httpx.AsyncClient, sent: bytes, kept: str | None
) -> None:
    """Backslashes are separators too, control and format characters are dropped and the name
    is cut to 255 bytes of UTF-8 (``..\\..\\win.ply`` was kept as ``\\..\\win.ply``, a NUL
    stayed in the name and a 1000-character name was cut at 255 characters)."""
    body, headers = raw_upload(sent, make_ply())
    r = await client.post("/v1/jobs", content=body, headers=headers)
    assert r.status_code == 202, r.text
    assert r.json()["input"]["filename"] == kept
    await client.delete(f"/v1/jobs/{r.json()['id']}")  # the queue is short


async def test_a_download_name_fits_255_bytes_with_its_suffix(client: httpx.AsyncClient) -> None:
    """The result's and the labels' names keep their suffix within 255 bytes of UTF-8 (the
    stem of a 255-character upload name got ``.clean.ply`` on top: 265 characters)."""
    body, headers = raw_upload("ö".encode() * 300 + b".ply", make_ply())
    job_id = (await client.post("/v1/jobs", content=body, headers=headers)).json()["id"]
    assert (await wait_finished(client, job_id))["status"] == "succeeded"
    for path, suffix in (("/result", ".clean.ply"), ("/labels?format=npy", ".labels.npy")):
        r = await client.get(f"/v1/jobs/{job_id}{path}")
        disposition = r.headers["content-disposition"]
        assert disposition.startswith("attachment; filename*=utf-8''")
        name = unquote(disposition.split("''", 1)[1])
        assert name.endswith(suffix)
        assert name.removesuffix(suffix).strip("ö") == ""
        assert 250 < len(name.encode()) <= 255


async def test_missing_scan_field(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/jobs", files={"params": (None, "{}", "application/json")})
    body = assert_problem(r, 422, "invalid-request")
    assert body["errors"][0]["field"] == "scan"


async def test_unknown_form_field(client: httpx.AsyncClient) -> None:
    files = {**upload(make_ply()), "extra": (None, "1")}
    body = assert_problem(await client.post("/v1/jobs", files=files), 422, "invalid-request")
    assert body["errors"][0]["field"] == "extra"


async def test_broken_multipart(client: httpx.AsyncClient) -> None:
    r = await client.post(
        "/v1/jobs",
        content=b'--xx\r\nContent-Disposition: form-data; name="scan"\r\n\r\nply\n',
        headers={"Content-Type": "multipart/form-data; boundary=xx"},
    )
    assert_problem(r, 422, "invalid-request")


@pytest.mark.parametrize("job_id", ["nope", "A" * 22, "../../etc"])
async def test_unknown_job(client: httpx.AsyncClient, job_id: str) -> None:
    for method, suffix in [("GET", ""), ("GET", "/result"), ("GET", "/labels"), ("DELETE", "")]:
        r = await client.request(method, f"/v1/jobs/{job_id}{suffix}")
        if job_id.startswith(".."):
            assert_problem(r, 404, "not-found")
        else:
            assert assert_problem(r, 404, "unknown-job")["job_id"] == job_id


def strings_in(value: Any) -> list[str]:
    """Every string in a JSON value, however deep."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [s for v in value.values() for s in strings_in(v)]
    if isinstance(value, list):
        return [s for v in value for s in strings_in(v)]
    return []


@pytest.mark.parametrize(
    ("method", "path", "status"),
    [
        ("GET", "/v1/jobs/{long}", 404),
        ("GET", "/v1/jobs/{long}/result", 404),
        ("DELETE", "/v1/jobs/{long}", 404),
        ("GET", "/nowhere/{long}", 404),
        ("PATCH", "/v1/jobs/{long}", 405),
    ],
)
async def test_every_string_of_a_problem_is_capped(
    client: httpx.AsyncClient, method: str, path: str, status: int
) -> None:
    """Every string member of a problem is cut to MAX_DETAIL_CHARS, as detail is (job_id
    echoed a 5000-character id in full, and a routing error's instance the whole path)."""
    long = "A" * 5000
    r = await client.request(method, path.format(long=long))
    assert r.status_code == status, r.text
    body = r.json()
    assert max(len(s) for s in strings_in(body)) <= MAX_DETAIL_CHARS
    if "job_id" in body:
        assert body["job_id"] == "A" * (MAX_DETAIL_CHARS - 1) + "…"
    assert len(r.content) < 5 * MAX_DETAIL_CHARS  # a few capped members, not the 5000


async def test_routing_errors_are_problems(client: httpx.AsyncClient) -> None:
    body = assert_problem(await client.get("/nowhere"), 404, "not-found")
    assert body["instance"] == "/nowhere"
    r = await client.put("/v1/jobs")
    assert_problem(r, 405, "method-not-allowed")
    assert r.headers["allow"] == "POST"
    r = await client.patch("/v1/jobs/" + "A" * 22)
    assert_problem(r, 405, "method-not-allowed")
    assert r.headers["allow"] == "DELETE, GET, HEAD"  # every route at the path, not the first


@pytest.mark.parametrize(
    ("method", "path", "allow"),
    [
        ("OPTIONS", "/", "GET, HEAD"),
        ("POST", "/static/console.css", "GET, HEAD"),
        ("POST", "/healthz", "GET, HEAD"),
        ("DELETE", "/problems/unknown-job", "GET, HEAD"),
        ("PUT", "/v1/jobs/", "POST"),
    ],
)
async def test_a_405_allows_what_the_routes_serve(
    client: httpx.AsyncClient, method: str, path: str, allow: str
) -> None:
    """Allow lists the methods the routes serve, HEAD with GET (it was read from the OpenAPI
    schema, which leaves out the console: ``Allow:`` was empty at ``/`` and ``/static/``, and
    HEAD, served wherever GET is, was never listed)."""
    r = await client.request(method, path)
    body = assert_problem(r, 405, "method-not-allowed")
    assert r.headers["allow"] == allow
    assert body["detail"] == f"{method} is not allowed here; allowed: {allow}"


async def test_query_validation_is_a_problem(
    client: httpx.AsyncClient, done_job: dict[str, Any]
) -> None:
    r = await client.get(f"/v1/jobs/{done_job['id']}/labels", params={"format": "xml"})
    body = assert_problem(r, 422, "invalid-request")
    assert body["errors"][0]["field"] == "query.format"


async def test_idempotency_key_replays_and_detects_reuse(
    client: httpx.AsyncClient, data_dir: Path
) -> None:
    key = {"Idempotency-Key": "station-7-scan-42"}
    ply = make_ply(seed=5)
    first = await client.post("/v1/jobs", files=upload(ply), headers=key)
    assert first.status_code == 202
    n_folders = len(job_folders(data_dir))
    again = await client.post("/v1/jobs", files=upload(ply), headers=key)
    assert again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["idempotent-replayed"] == "true"
    assert len(job_folders(data_dir)) == n_folders
    other = await client.post("/v1/jobs", files=upload(make_ply(seed=6)), headers=key)
    body = assert_problem(other, 422, "idempotency-key-reused")
    assert body["job_id"] == first.json()["id"]
    await wait_finished(client, first.json()["id"])


async def test_concurrent_requests_with_one_idempotency_key_make_one_job(tmp_path: Path) -> None:
    """Six simultaneous POSTs with one key each found the key free (it was recorded only once
    its job was submitted) and made 2-6 jobs. Now the first holds the key while it is
    admitted; the others get 409 idempotency-key-in-use with Retry-After, and their retry
    replays the one job."""
    async with running_app(settings_for(tmp_path, queue_size=16)) as (_, client):
        await _one_job_for_one_key(client, tmp_path)


async def _one_job_for_one_key(client: httpx.AsyncClient, data_dir: Path) -> None:
    key = {"Idempotency-Key": "station-7-burst"}
    ply = make_ply(seed=11, n=3000)
    answers = await asyncio.gather(
        *(client.post("/v1/jobs", files=upload(ply), headers=key) for _ in range(6))
    )
    made = job_folders(data_dir)
    ids = {r.json()["id"] for r in answers if r.status_code == 202}
    assert len(made) == 1, [r.status_code for r in answers]
    assert ids == made
    for r in answers:
        if r.status_code != 202:
            assert_problem(r, 409, "idempotency-key-in-use")
            assert int(r.headers["retry-after"]) >= 1
    retry = await client.post("/v1/jobs", files=upload(ply), headers=key)
    assert retry.status_code == 202
    assert retry.headers["idempotent-replayed"] == "true"
    assert {retry.json()["id"]} == ids
    await wait_finished(client, retry.json()["id"])


async def test_a_refused_upload_releases_its_idempotency_key(client: httpx.AsyncClient) -> None:
    key = {"Idempotency-Key": "station-7-refused"}
    bad = await client.post(
        "/v1/jobs", files=upload(make_ply(seed=12), params={"small_scale": {"k": 1}}), headers=key
    )
    assert bad.status_code == 422
    good = await client.post("/v1/jobs", files=upload(make_ply(seed=12)), headers=key)
    assert good.status_code == 202
    await wait_finished(client, good.json()["id"])


@pytest.mark.parametrize("stamps", [{"finished_at": 1e308}, {"created_at": -1e308}])
async def test_a_state_with_an_impossible_time_is_damaged(
    client: httpx.AsyncClient, data_dir: Path, stamps: dict[str, float]
) -> None:
    """A state.json that validated but held finished_at 1e308 made GET /v1/jobs/{id} a 500
    (OverflowError in job_view); out-of-range times now make the file damaged: 410
    job-damaged, and the folder is quarantined like any other damaged state."""
    job_id = new_job_id()
    folder = data_dir / "jobs" / job_id
    folder.mkdir()
    now = time.time()  # not expired: the times are read
    state = {"id": job_id, "owner": "", "status": "succeeded", "created_at": now}
    (folder / "state.json").write_text(json.dumps(state | {"finished_at": now} | stamps))
    r = await client.get(f"/v1/jobs/{job_id}")
    assert_problem(r, 410, "job-damaged")
    assert not folder.exists()
    assert any(p.name.startswith(job_id) for p in (data_dir / "quarantine").iterdir())


async def test_a_finished_jobs_damaged_outputs_are_job_damaged(
    client: httpx.AsyncClient, data_dir: Path
) -> None:
    """A truncated labels.npy made GET /labels a 500 (ValueError) and ?format=npy a 200 with
    the broken bytes; a result.ply removed by hand answered 404 unknown-job while the job
    said succeeded. All three are 410 job-damaged now."""
    job_id = (await client.post("/v1/jobs", files=upload(make_ply(seed=17)))).json()["id"]
    await wait_finished(client, job_id)
    folder = data_dir / "jobs" / job_id
    labels = folder / "labels.npy"
    labels.write_bytes(labels.read_bytes()[:40])
    assert_problem(await client.get(f"/v1/jobs/{job_id}/labels"), 410, "job-damaged")
    r = await client.get(f"/v1/jobs/{job_id}/labels?format=npy")
    assert_problem(r, 410, "job-damaged")
    (folder / "result.ply").unlink()
    r = await client.get(f"/v1/jobs/{job_id}/result")
    assert_problem(r, 410, "job-damaged")
    assert "result.ply is missing" in r.json()["detail"]
    assert (await client.get(f"/v1/jobs/{job_id}")).json()["status"] == "succeeded"


async def test_delete_finished_job_removes_files(client: httpx.AsyncClient, data_dir: Path) -> None:
    r = await client.post("/v1/jobs", files=upload(make_ply(seed=7)))
    job_id = r.json()["id"]
    await wait_finished(client, job_id)
    assert (await client.delete(f"/v1/jobs/{job_id}")).status_code == 204
    assert not (data_dir / "jobs" / job_id).exists()
    assert_problem(await client.get(f"/v1/jobs/{job_id}"), 404, "unknown-job")


async def test_one_shot_denoise(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/denoise", files=upload(make_ply(seed=8), name="s.ply"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    timing = dict(part.strip().split(";dur=") for part in r.headers["server-timing"].split(","))
    assert {"upload", "queue", "large_scale", "small_scale", "total"} <= set(timing)
    assert float(timing["total"]) > 0
    counts = dict(kv.split("=") for kv in r.headers["scanclean-counts"].split(";"))
    cloud = read_ply(r.content)
    assert cloud.vertex_count == int(counts["kept"])
    job_id = r.headers["scanclean-job-id"]
    assert r.headers["content-location"] == f"/v1/jobs/{job_id}/result"
    labels = (await client.get(f"/v1/jobs/{job_id}/labels")).json()
    assert labels["labels"].count(0) == int(counts["kept"])
    job = (await client.get(f"/v1/jobs/{job_id}")).json()
    assert job["stats"]["counts"]["kept"] == int(counts["kept"])


async def test_one_shot_with_bad_file_returns_the_job_problem(client: httpx.AsyncClient) -> None:
    r = await client.post("/v1/denoise", files=upload(make_ply()[:-3000]))
    body = assert_problem(r, 422, "malformed-ply")
    assert body["job_id"] == r.headers["scanclean-job-id"]
    assert body["instance"] == "/v1/denoise"


async def test_params_schema(client: httpx.AsyncClient) -> None:
    r = await client.get("/v1/params/schema")
    assert r.status_code == 200
    assert r.json() == DenoiseParams.model_json_schema()


async def test_problem_types_are_described(client: httpx.AsyncClient) -> None:
    r = await client.get("/problems/malformed-ply")
    assert r.status_code == 200
    assert r.json()["type"] == "/problems/malformed-ply"
    assert r.json()["status"] == 422
    assert_problem(await client.get("/problems/no-such"), 404, "not-found")


async def test_health_ready_metrics(client: httpx.AsyncClient, done_job: dict[str, Any]) -> None:
    assert (await client.get("/healthz")).json() == {"status": "ok"}
    ready = await client.get("/readyz")
    assert ready.status_code == 200
    assert ready.json()["ready"] is True
    assert ready.json()["workers_alive"] == 1
    text = (await client.get("/metrics")).text
    assert 'scanclean_jobs_total{outcome="succeeded"}' in text
    succeeded = next(
        float(line.split()[-1])
        for line in text.splitlines()
        if line.startswith('scanclean_jobs_total{outcome="succeeded"}')
    )
    assert succeeded >= 1
    for name in (
        "scanclean_queue_depth",
        "scanclean_jobs_running",
        "scanclean_pool_restarts_total",
        "scanclean_points_processed_total",
        'scanclean_stage_duration_seconds_count{stage="large_scale"}',
        'scanclean_http_requests_total{method="GET",route="/v1/jobs/{job_id}",status="200"}',
    ):
        assert name in text, name


async def test_request_id_is_echoed_or_made(client: httpx.AsyncClient) -> None:
    r = await client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    made = (await client.get("/healthz")).headers["x-request-id"]
    assert len(made) == 16
    bad = await client.get("/healthz", headers={"X-Request-ID": "no spaces allowed"})
    assert bad.headers["x-request-id"] != "no spaces allowed"


async def test_job_body_is_json_serialisable_problem_free(done_job: dict[str, Any]) -> None:
    assert json.loads(json.dumps(done_job)) == done_job
    assert set(done_job) == {
        "id", "status", "created_at", "started_at", "finished_at", "progress", "input",
        "params", "resolved_params", "stats", "error", "links",
    }  # fmt: skip


@pytest.mark.parametrize(
    "params",
    [
        {"large_scale": {"radius": 9.079244707973778e307, "tolerance": 5.96e-08}},
        {"small_scale": {"sigma_spatial": 5e-324, "spatial_bandwidth": 5e-324}},
        {"small_scale": {"curvature_bandwidth": 2.8e-76, "k": 149, "min_segment_size": 1255}},
    ],
)
async def test_extreme_params_are_a_client_error_not_a_500(
    client: httpx.AsyncClient, params: dict[str, Any]
) -> None:
    """Values the fuzzer found: valid one by one, numerically hopeless together."""
    r = await client.post("/v1/denoise", files=upload(make_ply(44, seed=9), params))
    assert r.status_code in (200, 422), r.text
    if r.status_code == 422:
        assert r.json()["type"] in ("/problems/invalid-params", "/problems/degenerate-input")


async def test_an_unexpected_error_is_a_problem_that_closes_the_connection(
    tmp_path: Path,
) -> None:
    """A bug in a handler answers 500 `internal-error` (problem+json, without the exception's
    text) and closes the connection: Starlette sends that answer outside every middleware, so
    the one that closes a connection whose request body is unread never saw it."""
    app = create_app(settings_for(tmp_path))

    async def broken() -> None:
        raise RuntimeError("a secret from the stack")

    app.router.routes.insert(0, APIRoute("/broken", broken, methods=["POST"]))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            r = await client.post("/broken", content=b"x" * 10_000)
    assert_problem(r, 500, "internal-error")
    assert "secret" not in r.text
    assert r.headers["connection"] == "close"
