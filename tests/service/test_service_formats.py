"""Formats over HTTP: a real ``scanclean serve`` takes LAS, PCD and XYZ uploads (detected by
content), answers in the input's format or the one asked for, labels every removed point with
its reason, and refuses unknown bytes and an all-removed result with problems."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import laspy
import numpy as np
import pytest
from _svc import REPO, LiveServer, assert_problem, live_server, make_ply, upload

from scanclean.core.formats import MissingExtraError, read_cloud, write_cloud
from scanclean.core.plyio import read_ply
from scanclean.service import jobfiles, plyheader
from scanclean.service.jobfiles import JobState
from scanclean.service.problems import problem_from_core
from scanclean.service.worker import MAX_POINTS_ENV, run_job

SCENE_PCD = REPO.parent / "shared/data/scans/pcl_scenes/table_scene_mug_stereo_textured.pcd"
#: Every ``_STRIDE``-th point of the 640 x 480 organised scene: ~4800 real points (NaNs too).
_STRIDE = 64
#: Classification of every point of the generated LAS file (ASPRS 2: ground).
GROUND = 2


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with live_server(tmp_path_factory.mktemp("formats")) as s:
        yield s


@pytest.fixture(scope="module")
def client(server: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=60) as c:
        yield c


def _las_bytes() -> bytes:
    """The test sphere (400 points, 10 far outliers) as LAS 1.2 with survey-like coordinates
    (mm scale, UTM-sized offset), every point classified ground."""
    cloud = read_ply(make_ply(400, outliers=10))
    pts = cloud.points()
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = np.array([1e-4, 1e-4, 1e-4])
    header.offsets = np.array([500_000.0, 4_000_000.0, 100.0])
    las = laspy.LasData(header, points=laspy.ScaleAwarePointRecord.zeros(len(pts), header=header))
    las.x, las.y, las.z = 500_000 + pts[:, 0], 4_000_000 + pts[:, 1], 100 + pts[:, 2]
    las.classification = np.full(len(pts), GROUND)
    las.intensity = np.arange(len(pts))
    buffer = io.BytesIO()
    las.write(buffer)
    return buffer.getvalue()


def _run(client: httpx.Client, scan: bytes, params: Any = None, name: str = "scan") -> Any:
    """Submit, wait until finished; the job's body."""
    r = client.post("/v1/jobs", files=upload(scan, params, name=name))
    assert r.status_code == 202, r.text
    return _wait(client, r.json()["id"])


def _wait(client: httpx.Client, job_id: str) -> Any:
    """Poll a job until it is finished; its body."""
    deadline = time.monotonic() + 120  # a cold worker compiles its kernels
    while time.monotonic() < deadline:
        body = client.get(f"/v1/jobs/{job_id}").json()
        if body["status"] in ("succeeded", "failed", "cancelled"):
            return body
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish")


def _succeeded(client: httpx.Client, scan: bytes, params: Any = None, name: str = "scan") -> Any:
    body = _run(client, scan, params, name)
    assert body["status"] == "succeeded", body["error"]
    return body


def test_las_in_las_out_with_removed_points_classified_noise(client: httpx.Client) -> None:
    body = _succeeded(client, _las_bytes(), {"output": {"removed": "keep"}}, name="site.las")
    assert body["input"]["format"] == "las"
    assert body["input"]["points"] == 410
    assert body["stats"]["output_format"] == "las"
    r = client.get(body["links"]["result"])
    assert r.status_code == 200
    assert r.headers["content-type"] == "application/vnd.las"
    assert 'filename="site.clean.las"' in r.headers["content-disposition"]
    las = laspy.read(io.BytesIO(r.content))
    labels = np.asarray(client.get(body["links"]["labels"]).json()["labels"])
    removed = labels != 0
    assert 0 < removed.sum() < len(labels)
    classes = np.asarray(las.classification)
    assert np.all(classes[removed] == 7)
    assert np.all(classes[~removed] == GROUND)
    np.testing.assert_array_equal(las.intensity, np.arange(410))  # input order, all kept
    np.testing.assert_allclose(las.header.offsets, [500_000.0, 4_000_000.0, 100.0])


def test_las_noise_class_is_configurable(client: httpx.Client) -> None:
    params = {"output": {"removed": "keep", "las_noise_class": 18}}
    body = _succeeded(client, _las_bytes(), params)
    las = laspy.read(io.BytesIO(client.get(body["links"]["result"]).content))
    labels = np.asarray(client.get(body["links"]["labels"]).json()["labels"])
    classes = np.asarray(las.classification)  # point format 3: 5-bit classes, 18 fits
    assert np.all(classes[labels != 0] == 18)
    assert np.all(classes[labels == 0] == GROUND)


def test_ply_output_asked_for_from_a_las_input(client: httpx.Client) -> None:
    body = _succeeded(client, _las_bytes(), {"output": {"format": "ply"}}, name="site.las")
    assert body["stats"]["output_format"] == "ply"
    r = client.get(body["links"]["result"])
    assert r.headers["content-type"] == "application/octet-stream"
    assert 'filename="site.clean.ply"' in r.headers["content-disposition"]
    cloud = read_ply(r.content)
    assert cloud.vertex_count == body["stats"]["counts"]["kept"] > 0
    # Georeferenced coordinates survive the change of format (double precision).
    assert np.all(np.abs(cloud.points()[:, 0] - 500_000) < 2)


@pytest.fixture(scope="module")
def scene_pcd() -> bytes:
    """A binary_compressed PCD of every 64th point of the PCL mug scene (NaNs included)."""
    cloud = read_cloud(SCENE_PCD)
    buffer = io.BytesIO()
    small = cloud.take_vertices(np.arange(0, cloud.vertex_count, _STRIDE))
    write_cloud(buffer, small, format="pcd", pcd_data="binary_compressed")
    return buffer.getvalue()


def test_pcd_scene_in_and_out(client: httpx.Client, scene_pcd: bytes) -> None:
    # The extension says PLY: the content decides.
    body = _succeeded(client, scene_pcd, name="mug.ply")
    assert body["input"]["format"] == "pcd"
    n = body["input"]["points"]
    assert n == 307_200 // _STRIDE
    counts = body["stats"]["counts"]
    assert counts["invalid"] > 0  # the scene's NaN pixels
    r = client.get(body["links"]["result"])
    assert 'filename="mug.clean.pcd"' in r.headers["content-disposition"]
    assert b"\nFIELDS x y z rgb" in r.content[:400]  # PCD again, its packed colour kept
    out = read_cloud(r.content)
    assert out.vertex_count == counts["kept"]
    assert {"red", "green", "blue"} <= set(out.vertex_property_names)
    assert np.all(np.isfinite(out.points()))


def test_las_output_keeping_nan_points_is_refused_before_the_work(
    client: httpx.Client, scene_pcd: bytes
) -> None:
    """LAS holds no NaN, and ``removed: keep`` writes the scene's NaN pixels: the job fails
    ``invalid-params`` naming the conflict, before denoising (it failed ``malformed-scan``
    after the whole run, when its result was written)."""
    params = {"output": {"format": "las", "removed": "keep"}}
    body = _run(client, scene_pcd, params, "mug.pcd")
    assert body["status"] == "failed"
    assert body["error"]["type"] == "/problems/invalid-params"
    assert "output.removed='drop'" in body["error"]["detail"]
    assert body["error"]["errors"][0]["field"] == "output.removed"
    dropped = _succeeded(client, scene_pcd, {"output": {"format": "las"}}, "mug.pcd")
    assert dropped["stats"]["output_format"] == "las"


def _list_property_ply() -> bytes:
    """The test sphere with a vertex list property ``idx`` (one index per point)."""
    header, body = make_ply(400, outliers=10).split(b"end_header\n")
    header += b"property list uchar int idx\nend_header\n"
    return header + b"".join(b"%s 1 %d\n" % (row, i) for i, row in enumerate(body.splitlines()))


@pytest.mark.parametrize("fmt", ["las", "pcd", "xyz"])
def test_an_output_format_that_cannot_hold_the_scan_is_an_invalid_param(
    client: httpx.Client, fmt: str
) -> None:
    """A PLY with a vertex list property, asked for as LAS, PCD or XYZ: the writer's refusal
    came after the whole run, as ``malformed-scan`` ("Malformed scan file"), though the scan is
    fine; it is ``invalid-params`` naming ``output.format``, before the work."""
    scan = _list_property_ply()
    r = client.post("/v1/denoise", files=upload(scan, {"output": {"format": fmt}}))
    doc = assert_problem(r, 422, "invalid-params")
    assert doc["errors"][0]["field"] == "output.format"
    assert "vertex list properties ['idx']" in doc["detail"]
    body = _run(client, scan, {"output": {"format": fmt}})
    assert body["status"] == "failed"
    assert body["error"]["type"] == "/problems/invalid-params"
    assert body["error"]["errors"][0]["field"] == "output.format"
    assert body["progress"]["stage"] == "starting"  # refused before the work
    assert (
        _succeeded(client, scan, {"output": {"format": "ply"}})["stats"]["output_format"] == "ply"
    )


def test_a_writer_refusing_the_output_names_the_parameter(client: httpx.Client) -> None:
    """What no check before the work sees, the writer's refusal, is the request's fault too:
    noise class 40 does not fit the input's LAS point format 3 (5-bit classes)."""
    params = {"output": {"removed": "keep", "las_noise_class": 40}}
    body = _run(client, _las_bytes(), params)
    assert body["status"] == "failed"
    assert body["error"]["type"] == "/problems/invalid-params"
    assert body["error"]["errors"][0]["field"] == "output.las_noise_class"
    assert "noise class 40 does not fit LAS point format 3" in body["error"]["detail"]


def test_labels_carry_the_reason_of_every_removed_point(client: httpx.Client) -> None:
    body = _succeeded(client, make_ply(400, outliers=10))
    counts = body["stats"]["counts"]
    assert counts["count_test"] + counts["residual_test"] == counts["outlier"] > 0
    doc = client.get(body["links"]["labels"]).json()
    assert doc["reason_legend"] == {"none": 0, "count_test": 1, "residual_test": 2, "invalid": 3}
    labels, reasons = np.asarray(doc["labels"]), np.asarray(doc["reasons"])
    assert reasons.shape == labels.shape == (410,)
    np.testing.assert_array_equal(reasons != 0, labels != 0)
    assert np.count_nonzero(reasons == 1) == counts["count_test"]
    assert np.count_nonzero(reasons == 2) == counts["residual_test"]
    assert set(np.flatnonzero(reasons == 1)) >= set(range(400, 410))  # the far-off points
    npy = client.get(body["links"]["labels"], params={"format": "npy", "field": "reasons"})
    assert npy.headers["content-type"] == "application/x-npy"
    np.testing.assert_array_equal(np.load(io.BytesIO(npy.content)), reasons)
    npy = client.get(body["links"]["labels"], params={"format": "npy"})
    np.testing.assert_array_equal(np.load(io.BytesIO(npy.content)), labels)


def test_xyz_text_in_and_out(client: httpx.Client) -> None:
    pts = read_ply(make_ply(400, outliers=10)).points()
    text = "\n".join(f"{x:.6f},{y:.6f},{z:.6f}" for x, y, z in pts).encode()
    body = _succeeded(client, text, name="scan.csv")
    assert body["input"] == {**body["input"], "format": "xyz", "points": 410}
    r = client.get(body["links"]["result"])
    assert r.headers["content-type"].startswith("text/plain")
    assert read_cloud(r.content).vertex_count == body["stats"]["counts"]["kept"]


def test_unknown_bytes_are_refused_at_upload(client: httpx.Client) -> None:
    r = client.post("/v1/jobs", files=upload(b"\x89PNG\r\n\x1a\n" + bytes(64), name="x.ply"))
    doc = assert_problem(r, 415, "unsupported-format")
    assert r.headers["content-type"] == "application/problem+json"
    assert "PNG" in doc["detail"]


def test_a_content_type_naming_a_format_helps_but_never_overrides_the_content(
    client: httpx.Client,
) -> None:
    # Two header lines before the rows: no format by content, XYZ by its content type.
    text = b"site 3\nx y z i\n" + b"".join(b"%d %d 0 1\n" % (i % 20, i // 20) for i in range(400))
    files = {"scan": ("scan.dat", text, "text/csv")}
    r = client.post("/v1/jobs", files={"scan": ("scan.dat", text, "application/octet-stream")})
    assert_problem(r, 415, "unsupported-format")
    r = client.post("/v1/jobs", files=files)
    assert r.status_code == 202, r.text
    assert r.json()["input"]["format"] == "xyz"
    # A PLY body declared as LAS is refused at upload, saying both.
    r = client.post("/v1/jobs", files={"scan": ("scan.las", make_ply(50), "application/vnd.las")})
    doc = assert_problem(r, 422, "malformed-scan")
    assert "LAS" in doc["detail"]
    assert "PLY" in doc["detail"]


def test_a_header_only_xyz_scan_has_no_points(client: httpx.Client) -> None:
    """A CSV with its header and no row was refused at upload as an unknown format (415):
    it is a text scan of no points, answered as any empty scan is."""
    r = client.post("/v1/denoise", files=upload(b"X,Y,Z,Intensity\n", name="empty.csv"))
    doc = assert_problem(r, 422, "degenerate-input")
    assert "no points" in doc["detail"]


ALL_REMOVED = {"large_scale": {"min_neighbors": 10_000}}


def test_everything_removed_fails_the_job(client: httpx.Client) -> None:
    body = _run(client, make_ply(200, outliers=5), ALL_REMOVED)
    assert body["status"] == "failed"
    error = body["error"]
    assert error["type"] == "/problems/everything-removed"
    assert error["status"] == 422
    assert error["counts"]["kept"] == 0
    assert error["counts"]["count_test"] == 205
    assert "205" in error["detail"]
    assert_problem(client.get(body["links"]["result"]), 409, "job-failed")


def test_everything_removed_answers_the_one_call_endpoint(client: httpx.Client) -> None:
    r = client.post("/v1/denoise", files=upload(make_ply(200, outliers=5), ALL_REMOVED))
    doc = assert_problem(r, 422, "everything-removed")
    assert doc["counts"]["input"] == 205


def test_everything_removed_kept_is_a_result(client: httpx.Client) -> None:
    params = {**ALL_REMOVED, "output": {"removed": "keep"}}
    body = _succeeded(client, make_ply(200, outliers=5), params)
    assert body["stats"]["counts"]["kept"] == 0


def test_missing_extra_is_refused_naming_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    scan = tmp_path / "scan"
    scan.write_bytes(_las_bytes())
    monkeypatch.setattr(plyheader.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(MissingExtraError) as info:
        plyheader.inspect_scan(scan)
    doc = problem_from_core(info.value)
    assert (doc["status"], doc["type"], doc["extra"]) == (
        415,
        "/problems/format-not-installed",
        "las",
    )
    assert "scanclean[las]" in doc["detail"]
    json.dumps(doc)  # a document the worker can store


def test_e57_in_gives_ply_out_and_the_points_counted_by_the_worker(
    client: httpx.Client, tmp_path: Path
) -> None:
    import pye57

    pts = read_ply(make_ply(400, outliers=10)).points().astype(np.float64)
    path = tmp_path / "station.e57"
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw(
        {"cartesianX": pts[:, 0], "cartesianY": pts[:, 1], "cartesianZ": pts[:, 2]},
        name="station 1",
    )
    e57.close()
    r = client.post("/v1/jobs", files=upload(path.read_bytes(), name="station.e57"))
    assert r.status_code == 202, r.text
    assert (r.json()["input"]["format"], r.json()["input"]["points"]) == ("e57", 0)  # undeclared
    body = _wait(client, r.json()["id"])
    assert body["status"] == "succeeded", body["error"]
    assert body["input"]["points"] == 410
    result = client.get(body["links"]["result"])
    assert 'filename="station.clean.ply"' in result.headers["content-disposition"]
    assert read_ply(result.content).vertex_count == body["stats"]["counts"]["kept"]


def test_the_worker_caps_formats_that_declare_no_count(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pts = read_ply(make_ply(400, outliers=10)).points()
    (tmp_path / jobfiles.INPUT).write_bytes("\n".join(f"{x} {y} {z}" for x, y, z in pts).encode())
    (tmp_path / jobfiles.PARAMS).write_text("{}")
    jobfiles.write_state(tmp_path, JobState(id="j" * 22, owner="", created_at=0, format="xyz"))
    monkeypatch.setenv(MAX_POINTS_ENV, "409")
    assert run_job(tmp_path) == "failed"
    state = jobfiles.read_state(tmp_path)
    assert state is not None
    assert state.error is not None
    assert (state.error["type"], state.error["points"]) == ("/problems/too-many-points", 410)
    assert not (tmp_path / jobfiles.RESULT).exists()


@pytest.mark.parametrize(
    ("damage", "named"),
    [("no input", jobfiles.INPUT), ("no params", jobfiles.PARAMS), ("bad params", jobfiles.PARAMS)],
)
def test_a_queued_job_whose_files_were_damaged_is_job_damaged(
    tmp_path: Path, damage: str, named: str
) -> None:
    # Changed on disk while the job waited (e.g. across a restart): they ended the job as
    # internal-error ("Unexpected FileNotFoundError", "ValidationError in the worker").
    (tmp_path / jobfiles.INPUT).write_bytes(make_ply(400))
    (tmp_path / jobfiles.PARAMS).write_text(
        '{"small_scale": {"k": 2}}' if damage == "bad params" else "{}"
    )
    if damage == "no input":
        (tmp_path / jobfiles.INPUT).unlink()
    if damage == "no params":
        (tmp_path / jobfiles.PARAMS).unlink()
    jobfiles.write_state(tmp_path, JobState(id="j" * 22, owner="", created_at=0, format="ply"))
    assert run_job(tmp_path) == "failed"
    state = jobfiles.read_state(tmp_path)
    assert state is not None
    assert state.error is not None
    assert state.error["type"] == "/problems/job-damaged", state.error
    assert named in state.error["detail"]
