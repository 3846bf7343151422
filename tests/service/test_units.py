"""Unit tests of the pure pieces: problem catalogue, header check, settings, logs, pool."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import threading
import time
from pathlib import Path

import pytest
from _svc import make_ply
from starlette.requests import Request

from scanclean.core.errors import (
    DegenerateInputError,
    ParameterError,
    PlyFormatError,
    ScancleanError,
)
from scanclean.service import jobfiles, uploads
from scanclean.service.budget import FIXED_BYTES
from scanclean.service.cli import _parser
from scanclean.service.cutoff import Cutoff
from scanclean.service.errors import ServiceError, problem_responses
from scanclean.service.executors import ExecutorClosedError, QueueFullError, wait_grace
from scanclean.service.executors.local import ProcessPool
from scanclean.service.jobfiles import JobState, JobStatus
from scanclean.service.logs import JsonFormatter, job_id_var, request_id_var
from scanclean.service.negotiation import preferred
from scanclean.service.plyheader import read_header
from scanclean.service.problems import PROBLEM_TYPES, problem, problem_from_core
from scanclean.service.settings import Settings


def test_problem_catalogue_is_consistent() -> None:
    assert len({t.uri for t in PROBLEM_TYPES.values()}) == len(PROBLEM_TYPES)
    for slug, kind in PROBLEM_TYPES.items():
        assert kind.uri == f"/problems/{slug}"
        assert 400 <= kind.status < 600
        assert kind.title
        assert kind.description
    # client errors never map to 5xx
    for slug in ("malformed-ply", "invalid-params", "degenerate-input", "too-many-points"):
        assert PROBLEM_TYPES[slug].status < 500


def test_core_errors_map_to_one_type_each() -> None:
    ply = problem_from_core(PlyFormatError("bad", element="vertex", line=12, row=3), job_id="j")
    assert ply["type"] == "/problems/malformed-ply"
    assert (ply["element"], ply["line"], ply["row"], ply["job_id"]) == ("vertex", 12, 3, "j")
    assert "offset" not in ply  # unknown context is left out, not null
    deg = problem_from_core(DegenerateInputError("few", n_points=2, required=4))
    assert (deg["type"], deg["status"], deg["n_points"], deg["required"]) == (
        "/problems/degenerate-input", 422, 2, 4,
    )  # fmt: skip
    par = problem_from_core(ParameterError("too small", field="small_scale.k"))
    assert par["type"] == "/problems/invalid-params"
    assert par["errors"] == [
        {"field": "small_scale.k", "message": "too small", "type": "parameter_error"}
    ]
    assert problem_from_core(ScancleanError("x"))["status"] == 422


def test_service_error_rejects_unknown_slugs() -> None:
    with pytest.raises(KeyError, match="no-such"):
        ServiceError("no-such", "x")
    doc = ServiceError("overloaded", "full", job_id="j", limit=3).document("/v1/jobs")
    assert doc == problem("overloaded", "full", job_id="j", instance="/v1/jobs", limit=3)


def test_problem_responses_group_by_status() -> None:
    out = problem_responses("unknown-job", "not-found", "overloaded")
    assert set(out) == {404, 503}
    assert "`unknown-job`" in out[404]["description"]
    assert "`not-found`" in out[404]["description"]


def write(tmp_path: Path, data: bytes) -> Path:
    path = tmp_path / "x.ply"
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_header_of_each_encoding(tmp_path: Path, encoding: str) -> None:
    header = read_header(write(tmp_path, make_ply(50, outliers=2, encoding=encoding)))
    assert header.format == encoding
    assert header.vertex_count == 52


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "first line must be 'ply'"),
        (b"PLY\n", "first line must be 'ply'"),
        (b"ply\nformat ascii 1.0\nelement vertex 3\n", "no 'end_header'"),
        (b"ply\nelement vertex 3\nend_header\n", "no 'format' line"),
        (b"ply\nformat ascii 2\nend_header\n", "unsupported PLY version"),
        (b"ply\nformat ascii 1.0\nelement vertex -1\nend_header\n", "non-negative integer"),
        (b"ply\nformat ascii 1.0\nbogus\nend_header\n", "unknown header keyword"),
        (b"ply\nformat ascii 1.0\nelement face 1\nend_header\n", "no 'vertex' element"),
    ],
)
def test_malformed_headers(tmp_path: Path, data: bytes, match: str) -> None:
    with pytest.raises(PlyFormatError, match=match):
        read_header(write(tmp_path, data))


def test_real_scan_header() -> None:
    from _svc import SCANS

    header = read_header(SCANS / "bun045.ply")
    assert header.format == "ascii"
    assert header.vertex_count == 40097
    assert header.elements["range_grid"] == 204800


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("SCANCLEAN_API_KEYS", " a , b,,")
    monkeypatch.setenv("SCANCLEAN_WORKERS", "3")
    monkeypatch.setenv("SCANCLEAN_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("SCANCLEAN_LOG_LEVEL", "WARNING")
    monkeypatch.setenv("SCANCLEAN_TEST_FAULT", "crash-worker")
    s = Settings()
    assert s.api_keys == ("a", "b")
    assert s.workers == 3
    assert s.jobs_dir == tmp_path / "jobs"
    assert s.log_level == "warning"
    assert s.test_fault == "crash-worker"
    assert Settings(workers=1).workers == 1  # explicit values win over the environment
    monkeypatch.setenv("SCANCLEAN_TEST_FAULT", "explode")
    with pytest.raises(ValueError, match="test_fault"):
        Settings()


@pytest.mark.parametrize("value", [",,,", " , "])
def test_api_keys_that_name_no_key_are_refused(monkeypatch: pytest.MonkeyPatch, value: str) -> None:
    """A typo that names no key must not start an open service (it did, with a warning);
    only an empty value runs open."""
    monkeypatch.setenv("SCANCLEAN_API_KEYS", value)
    with pytest.raises(ValueError, match="names no key"):
        Settings()
    monkeypatch.setenv("SCANCLEAN_API_KEYS", "")
    assert Settings().api_keys == ()


def test_a_worker_memory_budget_no_job_fits_in_is_refused() -> None:
    """1 byte started a service that refused every job with "a memory budget of -1 MiB"."""
    with pytest.raises(ValueError, match="at least 67108864"):
        Settings(worker_memory_bytes=1)
    assert Settings(worker_memory_bytes=0).worker_memory_bytes == 0  # unlimited
    assert Settings(worker_memory_bytes=FIXED_BYTES).worker_memory_bytes == FIXED_BYTES


def test_defaults() -> None:
    s = Settings(_env_file=None)  # type: ignore[call-arg]
    assert (s.port, s.workers, s.api_keys) == (8000, 2, ())


def test_cli_flags() -> None:
    args = _parser().parse_args(["--host", "0.0.0.0", "--port", "9", "--workers", "4"])
    assert (args.host, args.port, args.workers) == ("0.0.0.0", 9, 4)
    assert _parser().parse_args([]).port is None  # unset flags leave the environment alone


def test_json_log_lines_carry_ids() -> None:
    record = logging.LogRecord(
        "scanclean.service", logging.INFO, __file__, 1, "hi %s", ("x",), None
    )
    record.outcome = "succeeded"
    t1, t2 = request_id_var.set("req-1"), job_id_var.set("job-1")
    try:
        line = json.loads(JsonFormatter().format(record))
    finally:
        job_id_var.reset(t2)
        request_id_var.reset(t1)
    assert line["msg"] == "hi x"
    assert line["level"] == "info"
    assert (line["request_id"], line["job_id"], line["outcome"]) == ("req-1", "job-1", "succeeded")
    assert line["ts"].endswith("Z")


def test_accept_negotiation_weighs_q_values() -> None:
    """The offer Accept prefers, by q-value then specificity then the offers' order (npy was
    chosen by a substring test, ``q=0`` included)."""
    offers = ("application/json", "application/x-npy")
    assert preferred(None, offers) == preferred("", offers) == "application/json"
    assert preferred(" , garbage", offers) == "application/json"  # no valid range: no limit
    assert preferred("text/html", offers) is None
    assert preferred("*/*", ()) is None
    assert preferred("application/x-npy;q=0", offers) is None
    assert preferred("application/x-npy;q=0, application/json", offers) == "application/json"
    assert preferred("application/*;q=0.3, application/x-npy;q=0.4", offers) == offers[1]
    assert preferred("application/x-npy;q=1.5, application/json;q=0.1", offers) == offers[0]


def test_atomic_writes_leave_no_temporaries(tmp_path: Path) -> None:
    state = JobState(id="j", owner="", created_at=time.time())
    jobfiles.write_state(tmp_path, state)
    jobfiles.write_state(tmp_path, state.model_copy(update={"status": JobStatus.RUNNING}))
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]
    loaded = jobfiles.read_state(tmp_path)
    assert loaded is not None
    assert loaded.status is JobStatus.RUNNING
    assert jobfiles.read_state(tmp_path / "missing") is None

    def boom(_f: object) -> None:
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        jobfiles.atomic_write_with(tmp_path / "state.json", boom)
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_pool_bounds_cancels_queued_and_refuses_after_shutdown(tmp_path: Path) -> None:
    pool = ProcessPool(1, 1, 30, env={"SCANCLEAN_TEST_FAULT": "hang-worker"})
    pool.start()
    try:
        dirs = []
        for name in ("a", "b"):
            d = tmp_path / name
            d.mkdir()
            (d / jobfiles.INPUT).write_bytes(make_ply())
            (d / jobfiles.PARAMS).write_text("{}")
            jobfiles.write_state(d, JobState(id=name, owner="", created_at=time.time()))
            dirs.append(d)
        running = pool.submit("a", dirs[0])
        queued = pool.submit("b", dirs[1])
        with pytest.raises(QueueFullError):
            pool.submit("c", tmp_path)
        deadline = time.monotonic() + 30
        while pool.stats().running != 1:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert pool.cancel("b") is True
        assert queued.cancelled()
        assert pool.cancel("nope") is False
        assert pool.cancel("a") is True
        assert running.result(timeout=10).kind == "cancelled"
    finally:
        pool.shutdown(grace_s=0)
    with pytest.raises(ExecutorClosedError):
        pool.submit("d", tmp_path)
    assert pool.stats().alive == 0


def test_pool_protocol_is_satisfied_by_both_executors() -> None:
    from concurrent.futures import ThreadPoolExecutor

    from scanclean.service.executors import Executor
    from scanclean.service.executors.futures import FuturesExecutor

    executors: list[Executor] = [
        ProcessPool(1, 0, 1),
        FuturesExecutor(ThreadPoolExecutor(1), workers=1, queue_size=0),
    ]
    for ex in executors:
        assert ex.stats().workers == 1
        ex.shutdown()


def test_serve_refuses_bad_settings(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from scanclean.service.cli import serve_main

    monkeypatch.setenv("SCANCLEAN_QUEUE_SIZE", "lots")
    assert serve_main(["--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert "SCANCLEAN_WORKERS" in err
    assert "SCANCLEAN_QUEUE_SIZE" in err


def test_numerical_errors_of_kernels_are_recognised() -> None:
    from scanclean.service.worker import _arithmetic_cause

    try:
        try:
            1 / 0  # noqa: B018
        except ZeroDivisionError as inner:
            raise SystemError("kernel returned a result with an exception set") from inner
    except SystemError as outer:
        found = _arithmetic_cause(outer)
    assert isinstance(found, ZeroDivisionError)
    assert _arithmetic_cause(OverflowError("x")) is not None
    assert _arithmetic_cause(RuntimeError("bug")) is None


def test_the_worker_costs_a_job_at_the_clouds_own_k() -> None:
    # Admission has the header only and costs an automatic k at k_max (128); the worker
    # measures the cloud: a low-noise scan resolves k = 24 and fits untiled where k_max
    # would have tiled it, while the same budget still tiles an explicit k = 128.
    import numpy as np

    from scanclean.core.params import DenoiseParams
    from scanclean.core.pipeline import automatic_k, denoise
    from scanclean.core.synthetic import make_scan
    from scanclean.service.budget import smallest_k, tile_points_for_cloud, tile_points_for_job

    points = make_scan("sphere", 40_000, noise=0.001, rng=np.random.default_rng(0)).points
    params = DenoiseParams()
    assert automatic_k(points, params) == denoise(points).params.small_scale.k == 24
    budget = 150 * 2**20  # k 24: 132 MiB untiled; k 128: 247 MiB, tiles under 10,000 points
    assert tile_points_for_job(len(points), smallest_k(params), budget) is None
    with pytest.raises(ValueError, match="too small"):
        tile_points_for_job(len(points), params, budget)  # k_max: not even in tiles
    assert tile_points_for_cloud(points, params, budget) is None
    explicit = DenoiseParams(small_scale={"k": 128})
    with pytest.raises(ValueError, match="too small"):
        tile_points_for_cloud(points, explicit, budget)


def test_the_grace_period_ends_when_the_jobs_do_or_a_hurry_is_set() -> None:
    """wait_grace (every executor's shutdown): it returns when the jobs are done, when the
    grace period is over, or at once when hurried (a second Ctrl-C)."""
    hurry = threading.Event()
    start = time.monotonic()
    wait_grace(lambda: time.monotonic() - start > 0.3, 30.0, hurry)
    assert 0.3 < time.monotonic() - start < 5  # done
    start = time.monotonic()
    wait_grace(lambda: False, 0.3, None)
    assert 0.3 <= time.monotonic() - start < 5  # grace over
    threading.Timer(0.2, hurry.set).start()
    start = time.monotonic()
    wait_grace(lambda: False, 30.0, hurry)
    assert time.monotonic() - start < 5  # hurried


def _body_of(chunks: list[tuple[float, bytes]]) -> Request:
    """A request whose body arrives as ``chunks``: (seconds to wait first, bytes)."""
    parts = iter(chunks)

    async def receive() -> dict[str, object]:
        try:
            pause, data = next(parts)
        except StopIteration:
            return {"type": "http.request", "body": b"", "more_body": False}
        await asyncio.sleep(pause)
        return {"type": "http.request", "body": data, "more_body": True}

    return Request({"type": "http", "method": "POST", "headers": []}, receive)


async def _drain(
    request: Request, window_s: float, min_rate: float, cutoff: Cutoff | None = None
) -> int:
    batches = uploads._batches(request, 1 << 30, window_s, min_rate, cutoff)
    return sum([len(b) async for b in batches])


def test_a_silent_body_times_out() -> None:
    t0 = time.monotonic()
    with pytest.raises(ServiceError, match=r"sent nothing for 0\.2 s") as info:
        asyncio.run(_drain(_body_of([(0.0, b"x"), (5.0, b"y")]), 0.2, 0))
    assert info.value.slug == "request-timeout"
    assert time.monotonic() - t0 < 1.0


def test_a_cutoff_ends_a_body_between_chunks_with_its_problem() -> None:
    """Tripped from another thread (the stop signal's handler, the drain's thread), a cut-off
    ends a body at once, not at its end, with its problem, the bytes received and
    Connection: close (the rest is not read); once tripped, it stops the next body before
    its first chunk."""
    cutoff = Cutoff()
    body = [(0.05, b"x" * 100)] * 100  # 5 s
    stop = ServiceError("draining", "stopping", headers={"Retry-After": "7"})
    threading.Timer(0.3, cutoff.trip, [stop]).start()
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as info:
        asyncio.run(_drain(_body_of(body), 30, 0, cutoff))
    assert time.monotonic() - t0 < 1.0
    assert info.value.slug == "draining"
    assert info.value.headers == {"Retry-After": "7", "Connection": "close"}
    assert re.fullmatch(
        r"stopping \(the upload was stopped after \d+00 bytes of its body; nothing of it was "
        r"kept\)",
        info.value.detail,
    )
    cutoff.trip(ServiceError("draining", "tripped twice"))  # the first problem stays
    with pytest.raises(ServiceError, match=r"^stopping \(the upload was stopped after 0 bytes"):
        asyncio.run(_drain(_body_of(body), 30, 0, cutoff))
    assert asyncio.run(_drain(_body_of(body[:3]), 30, 0, Cutoff())) == 300  # never tripped


def test_a_trickling_body_is_cut_off_after_the_window() -> None:
    """A byte every 0.05 s was never silent for the idle timeout and was read for ever; now
    it is cut once a window's rate is below the floor."""
    trickle = [(0.05, b"x")] * 40  # 20 bytes/s for 2 s
    t0 = time.monotonic()
    with pytest.raises(ServiceError) as info:
        asyncio.run(_drain(_body_of(trickle), 0.5, 1000))
    assert info.value.slug == "request-timeout"
    assert "below the service's minimum of 1000 bytes/s" in info.value.detail
    assert time.monotonic() - t0 < 1.0  # at the end of the first window, not of the body


def test_a_burst_then_a_trickle_is_cut_and_a_steady_slow_body_is_not() -> None:
    """The window slides: a fast start does not buy time for a trickle after it; a body
    steadily above the floor is read whole however long it takes."""
    burst = [(0.0, b"x" * 100_000)] + [(0.05, b"x")] * 40
    with pytest.raises(ServiceError):
        asyncio.run(_drain(_body_of(burst), 0.5, 1000))
    steady = [(0.05, b"x" * 100)] * 30  # 2000 bytes/s for 1.5 s, three windows
    assert asyncio.run(_drain(_body_of(steady), 0.5, 1000)) == 3000
    assert asyncio.run(_drain(_body_of(steady), 0.5, 0)) == 3000
