"""Station client of the scanclean service (``httpx``): :class:`Client` and :class:`AsyncClient`.

A scanning station uploads a scan, waits for the job and downloads the cleaned cloud and the
labels, over a network and a service that may be busy, restarting or briefly unreachable::

    from scanclean.client import Client

    with Client("http://scanclean:8000", api_key="...") as client:
        outcome = client.denoise("scan.ply", params={"small_scale": {"k": 32}}, output="clean.ply")

What the client does for you
----------------------------
* ``503`` (queue full, draining), ``502``/``504``, ``507`` with ``Retry-After`` (the data disk
  is full, nothing was kept) and ``409 idempotency-key-in-use`` (an earlier attempt of this
  upload is still being admitted): waits ``Retry-After`` seconds (never
  less, plus up to ``jitter`` more so that stations do not return in lock-step) and retries;
  connection failures and timeouts back off exponentially with full jitter. Time spent
  waiting is bounded per call by :attr:`RetryPolicy.max_wait_s`.
* One ``Idempotency-Key`` per scan, reused by every retry of its upload, so a retry after a
  lost response returns the job that was created instead of creating a second one.
* Polls ``GET /v1/jobs/{id}`` with a growing interval and reports the job's progress.
* Retries a download that breaks off (and one whose length does not match); a result that
  breaks off mid-body is resumed where it stopped (``Range``, checked by ``If-Range`` against
  its ``ETag``), not fetched again from its first byte.
* Sends a scan given as a path from its file, read as it is sent (never whole in memory),
  and read again for each retry.
* Streams a result to a file (``output=``, :meth:`Client.save_result`) as it comes, into a
  temporary file beside it that is renamed to it once whole (a 2M-point ASCII result: 169 MB);
  :class:`AsyncClient` opens, writes and renames it in other threads, off the event loop.
* A job that failed because the service restarted, its worker crashed or its Dask cluster was
  lost is submitted again (:attr:`RetryPolicy.resubmits` times, with a new key).
* Every other problem document raises :class:`RemoteError`, one line naming its type.

The request logic is written once, as generators that yield the requests to send and the
pauses to make (:class:`_Flows`); :class:`Client` and :class:`AsyncClient` only carry them out.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import io
import json
import os
import random
import re
import time
import urllib.parse
import uuid
from collections.abc import Callable, Generator, Mapping
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from email.utils import parsedate_to_datetime
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self, TypeVar

import httpx
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from scanclean._upload import upload_request

__all__ = ["AsyncClient", "Client", "Outcome", "RemoteError", "RetryPolicy"]

#: A job document (``GET /v1/jobs/{id}``) as JSON.
JobDocument = dict[str, Any]
#: Called with every job document seen while waiting (status, progress, ...).
OnJob = Callable[[JobDocument], None]
#: A scan: its bytes, or the path of a file.
Scan = bytes | str | os.PathLike[str]
#: Parameters: a JSON object, its text, or a :class:`~scanclean.core.params.DenoiseParams`.
Params = Mapping[str, Any] | str | BaseModel | None
#: Opens the file a download is written into (see :func:`scanclean._files.output_file`).
Save = Callable[[], AbstractContextManager[BinaryIO]]
#: Where a result is saved: a path (``-`` is standard output, as for ``scanclean submit -o``).
Output = str | os.PathLike[str]

FINISHED = frozenset({"succeeded", "failed", "cancelled"})
#: Failures after which the same scan may well succeed when submitted again.
RESUBMITTABLE = frozenset(
    {"/problems/server-restarted", "/problems/worker-crashed", "/problems/cluster-unavailable"}
)
#: Statuses that mean "not now": retried after Retry-After or a back-off.
_TRANSIENT = frozenset({502, 503, 504})
#: Problems that mean "not now" under another status: another request with this upload's
#: Idempotency-Key (an earlier attempt of ours the server is still admitting) holds it (409).
_TRANSIENT_PROBLEMS = frozenset({"/problems/idempotency-key-in-use"})
#: Answers tried before a download whose 206 answers do not continue its bytes is an error (a
#: body cut short, or of another length than its Content-Length, is a transport error: retried
#: in ``exchange``).
_DOWNLOAD_ATTEMPTS = 5
#: Bytes of a download :class:`AsyncClient` hands to a thread to write at a time.
_WRITE_BYTES = 1 << 20

T = TypeVar("T")


@dataclass(frozen=True)
class RetryPolicy:
    """How long and how often to retry.

    Attributes
    ----------
    max_wait_s : float
        Most seconds one call (an upload, one poll, a download) spends waiting before it
        gives up with a ``RemoteError`` of kind ``unavailable``.
    backoff_s : float
        First back-off after a connection failure; doubles up to ``max_backoff_s``.
    max_backoff_s : float
    poll_s : float
        First interval between polls of a running job; grows by half up to ``max_poll_s``.
    max_poll_s : float
    jitter : float
        A ``Retry-After`` of t seconds is honoured as a wait drawn from [t, t · (1 + jitter)]
        (t at least ``backoff_s``).
    resubmits : int
        Times a scan is submitted again after a failure in :data:`RESUBMITTABLE`.
    """

    max_wait_s: float = 300.0
    backoff_s: float = 0.5
    max_backoff_s: float = 10.0
    poll_s: float = 0.25
    max_poll_s: float = 5.0
    jitter: float = 0.5
    resubmits: int = 1


class RemoteError(Exception):
    """The service refused or failed a request (or could not be reached in time).

    Attributes
    ----------
    kind : str
        The problem type's slug (``unauthorized``, ``malformed-ply``, ``overloaded``, ...),
        or ``unavailable`` (no answer in time), ``unexpected-response`` (not a problem
        document), ``job-failed`` (with the job's own problem in ``problem``).
    status : int or None
        HTTP status, when there was an answer.
    problem : dict or None
        The problem document (RFC 9457).
    """

    def __init__(
        self,
        kind: str,
        message: str,
        *,
        status: int | None = None,
        problem: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(" ".join(message.split()))
        self.kind = kind
        self.status = status
        self.problem = dict(problem) if problem is not None else None

    @classmethod
    def from_response(cls, response: httpx.Response) -> RemoteError:
        """The error a (non-success) response stands for."""
        try:
            doc = response.json()
        except ValueError:
            doc = None
        if isinstance(doc, dict) and isinstance(doc.get("type"), str):
            return cls.from_problem(doc, status=response.status_code)
        text = response.text[:200] or response.reason_phrase
        return cls(
            "unexpected-response",
            f"HTTP {response.status_code} from {response.request.url}: {text}",
            status=response.status_code,
        )

    @classmethod
    def from_problem(cls, doc: Mapping[str, Any], *, status: int | None = None) -> Self:
        """The error of a problem document (its ``detail``, else its ``title``)."""
        kind = str(doc.get("type", "")).rsplit("/", 1)[-1] or "unknown"
        detail = doc.get("detail") or doc.get("title") or kind
        return cls(kind, f"{kind}: {detail}", status=status or doc.get("status"), problem=doc)


@dataclass(frozen=True)
class Outcome:
    """A finished job and what was downloaded.

    Attributes
    ----------
    job : dict
        The final job document (``stats``, ``resolved_params``, timestamps, ...).
    result : bytes
        The cleaned cloud (in the scan's format unless the params name another); empty when
        it was written to a file instead (``denoise(..., output=...)``).
    labels : (n,) uint8 ndarray or None
        One label per input point (0 kept, 1 outlier, 2 invalid), when asked for.
    submissions : int
        Jobs created for this scan (2 when it had to be submitted again).
    """

    job: JobDocument
    result: bytes
    labels: npt.NDArray[np.uint8] | None
    submissions: int = 1


@dataclass(frozen=True)
class _Pause:
    seconds: float


class _BrokenBody(httpx.TransportError):
    """A body cut off after its status line and headers (or of another length than its
    Content-Length): that response, and the download whose file got the bytes that came
    (``None``: they were read into memory). A transport error like any other, so every flow
    retries it."""

    def __init__(
        self, cause: httpx.TransportError, response: httpx.Response, into: _Resume | None
    ) -> None:
        super().__init__(f"{cause} (after {response.num_bytes_downloaded} bytes of the body)")
        self.response, self.into = response, into


def _checked(response: httpx.Response, into: _Resume | None) -> httpx.Response:
    """``response``, its body read to the end.

    Raises
    ------
    _BrokenBody
        The bytes that came (counted as sent, before any Content-Encoding is undone) are
        fewer or more than its Content-Length: a broken download, retried like any other. A
        short body in a download's file is kept to be continued; a long one is not.
    """
    declared = response.headers.get("content-length", "")
    got = response.num_bytes_downloaded
    if declared.isdigit() and int(declared) != got:
        cause = httpx.RemoteProtocolError(f"{got} bytes of a {declared}-byte body")
        raise _BrokenBody(cause, response, into if got < int(declared) else None)
    return response


class _Resume:
    """A download into ``file`` (binary, seekable), and what it has received so far, to ask
    only for the rest when its body breaks off (RFC 9110 §14).

    The body of a 200 replaces what the file held. A server that offers ranges for it
    (``Accept-Ranges: bytes``, an ``ETag``, no Content-Encoding) is then asked for
    ``bytes=<received>-`` with ``If-Range: <ETag>``: the body of a 206 that continues the
    bytes received is appended; a 200 (the file changed, or ranges are ignored) replaces
    them. Any other answer is read into memory as usual (:meth:`take`)."""

    def __init__(self, file: BinaryIO) -> None:
        self.file = file
        self.received = 0
        self.etag: str | None = None
        self._taken = False  # whether the last answer's body went into the file

    def reset(self) -> None:
        """Forget what was received: the next request asks for the whole file."""
        self.received, self.etag = 0, None
        self.file.seek(0)
        self.file.truncate()

    def headers(self) -> dict[str, str]:
        if not self.received or self.etag is None:
            return {}
        return {"Range": f"bytes={self.received}-", "If-Range": self.etag}

    def take(self, response: httpx.Response) -> bool:
        """Whether the body of ``response``, whose head just came, goes into the file (then
        through :meth:`write`): that of any success but a 206 that does not continue the
        bytes received."""
        if not response.is_success:
            self._taken = False
        elif response.status_code != 206:
            self.reset()
            self.etag = response.headers["etag"] if _offers_ranges(response) else None
            self._taken = True
        else:
            self._taken = self._continues(response)
        return self._taken

    def write(self, data: bytes) -> None:
        self.file.write(data)
        self.received += len(data)

    def write_all(self, chunks: list[bytes]) -> None:
        """:meth:`write` each of ``chunks``, in order."""
        for chunk in chunks:
            self.write(chunk)

    def absorb(self, exc: httpx.TransportError) -> None:
        """After a transport error: keep what a broken body brought to the file when the
        next request can continue it."""
        if isinstance(exc, _BrokenBody) and (exc.into is not self or self.etag is None):
            self.reset()

    def complete(self, response: httpx.Response) -> bool:
        """Whether the file is whole once the body of ``response``, a success, was read; if
        it is not, it is emptied (the next request asks for the whole file)."""
        if self._taken and response.status_code != 206:
            return True
        match = re.fullmatch(r"bytes \d+-\d+/(\d+)", response.headers.get("content-range", ""))
        if self._taken and match is not None and int(match.group(1)) == self.received:
            return True
        self.reset()
        return False

    def _continues(self, response: httpx.Response) -> bool:
        start = re.match(r"bytes (\d+)-", response.headers.get("content-range", ""))
        same = response.headers.get("etag") == self.etag
        return start is not None and int(start.group(1)) == self.received and same


@dataclass(frozen=True)
class _Download:
    """A request whose successful body goes into a file (:class:`_Resume`), not into
    memory."""

    request: httpx.Request
    resume: _Resume


def _request_of(step: httpx.Request | _Download) -> httpx.Request:
    return step.request if isinstance(step, _Download) else step


def _destination(step: httpx.Request | _Download, response: httpx.Response) -> _Resume | None:
    """Where the body of ``response`` to ``step`` goes: the download's file, or ``None`` for
    memory."""
    return step.resume if isinstance(step, _Download) and step.resume.take(response) else None


def _offers_ranges(response: httpx.Response) -> bool:
    return (
        response.headers.get("accept-ranges") == "bytes"
        and "etag" in response.headers
        and response.headers.get("content-encoding", "identity") == "identity"
    )


@dataclass(frozen=True)
class _Blocking:
    """A call that may block on the disk (opening the file a result is saved to, making it
    the output): :class:`Client` makes it, :class:`AsyncClient` makes it in a thread, off the
    event loop. Its value is sent to the flow, an exception it raises thrown into it."""

    call: Callable[[], Any]


#: What a flow yields: a request to send, or a pause.
def service_url(text: str) -> str:
    """``text`` if it is a service's base URL: ``http://`` or ``https://``, a host, maybe a
    port and a path prefix, no query or fragment (the API's paths are appended to it).

    Anything else would reach httpx only at the first request, whose ``UnsupportedProtocol``
    is a transport error: retried, as for a service that is down, for ``max_wait_s``.

    Raises
    ------
    ValueError
        Naming what is wrong, with a guess when the scheme is missing.
    """
    parts = urllib.parse.urlsplit(text)
    try:
        port = parts.port
    except ValueError:  # a port that is no number, or out of range
        port = 0
    web = parts.scheme.lower() in ("http", "https") and bool(parts.hostname) and port != 0
    if web and not (parts.query or parts.fragment):
        return text
    hint = f"; did you mean http://{text}?" if "://" not in text else ""
    raise ValueError(
        f"{text!r} is not a service URL: it needs http:// or https:// and a host, "
        f"e.g. http://host:8000{hint}"
    )


_Step = httpx.Request | _Download | _Pause | _Blocking
#: A flow: yields steps, receives the response to each request (None after a pause, the value
#: of a blocking call) or has the transport error (the call's exception) thrown into it,
#: returns its result.
_Flow = Generator[_Step, Any, T]


@dataclass
class _Flows:
    """The client's request logic, free of I/O (see the module docstring)."""

    base_url: str
    api_key: str | None
    policy: RetryPolicy
    rng: random.Random = field(default_factory=random.Random)

    def __post_init__(self) -> None:
        service_url(self.base_url)  # a bad one fails here, not after max_wait_s of retries

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.api_key}"} if self.api_key else {}

    def url(self, path: str) -> str:
        return self.base_url.rstrip("/") + path

    # -- building blocks --------------------------------------------------------------------

    def exchange(
        self,
        build: Callable[[], httpx.Request | _Download],
        on_error: Callable[[httpx.TransportError], None] | None = None,
    ) -> _Flow[httpx.Response]:
        """Send the request ``build`` makes until the answer is not transient; return it.

        Connection failures, 502/503/504, a 507 with ``Retry-After`` and the problems of
        :data:`_TRANSIENT_PROBLEMS` are retried (``Retry-After`` honoured) while the
        time waited stays within ``policy.max_wait_s``; any other answer is returned as is.
        ``on_error`` sees each transport error before the retry.
        """
        waited, backoff = 0.0, self.policy.backoff_s
        while True:
            step = build()
            request = _request_of(step)
            try:
                response: httpx.Response | None = yield step
            except httpx.TransportError as exc:
                if on_error is not None:
                    on_error(exc)
                reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                delay = self.rng.uniform(0.0, backoff)  # full jitter
                backoff = min(2 * backoff, self.policy.max_backoff_s)
            else:
                assert response is not None
                if not _transient(response):
                    return response
                reason = str(RemoteError.from_response(response))
                after = _retry_after(response)
                if after is None:
                    delay = self.rng.uniform(0.0, backoff)
                    backoff = min(2 * backoff, self.policy.max_backoff_s)
                else:
                    # At least the first back-off: a server answering "Retry-After: 0" (or a
                    # date in the past) over and over was retried at once, without end, since
                    # only pauses count towards max_wait_s.
                    after = max(after, self.policy.backoff_s)
                    delay = after * self.rng.uniform(1.0, 1.0 + self.policy.jitter)
            if waited + delay > self.policy.max_wait_s:
                raise RemoteError(
                    "unavailable",
                    f"unavailable: {request.method} {request.url} gave up after waiting "
                    f"{waited:.0f} s "
                    f"(limit {self.policy.max_wait_s:g} s); last: {reason}",
                )
            yield _Pause(delay)
            waited += delay

    def fetch(self, path: str, accept: str | None = None) -> _Flow[httpx.Response]:
        """GET ``path``; a success, else :class:`RemoteError`. A body shorter or longer
        than its ``Content-Length`` is a transport error (:func:`_checked`): fetched again."""
        headers = self.headers() | ({"Accept": accept} if accept else {})
        response = yield from self.exchange(
            lambda: httpx.Request("GET", self.url(path), headers=headers)
        )
        if not response.is_success:
            raise RemoteError.from_response(response)
        return response

    def download(self, path: str, file: BinaryIO) -> _Flow[None]:
        """GET a file (a job's result) into ``file`` (binary, seekable; emptied first). Like
        :meth:`fetch`, but the body goes to the file as it comes, not into memory, and a body
        that breaks off is resumed from where it stopped where the server allows
        (:class:`_Resume`)."""
        resume = _Resume(file)
        resume.reset()
        for _ in range(_DOWNLOAD_ATTEMPTS):
            response = yield from self.exchange(
                lambda: _Download(
                    httpx.Request("GET", self.url(path), headers=self.headers() | resume.headers()),
                    resume,
                ),
                on_error=resume.absorb,
            )
            if response.status_code == 416 and resume.received:  # had it all: ask again
                resume.reset()
                continue
            if not response.is_success:
                raise RemoteError.from_response(response)
            if resume.complete(response):
                return
        raise RemoteError(
            "unavailable",
            f"unavailable: GET {self.url(path)}: {_DOWNLOAD_ATTEMPTS} answers in a row did not "
            "continue the bytes received",
        )

    def result(self, job_id: str, save: Save | None) -> _Flow[bytes]:
        """The result of a succeeded job: its bytes, or ``b""`` once it is in the file that
        ``save`` opens (which is left alone unless the download is whole)."""
        path = f"/v1/jobs/{job_id}/result"
        if save is None:
            buffer = io.BytesIO()
            yield from self.download(path, buffer)
            return buffer.getvalue()
        # Opening the file and making it the output once whole (a rename, or a copy to
        # standard output) are steps: they may block on the disk (see _Blocking).
        opened = save()
        file: BinaryIO = yield _Blocking(opened.__enter__)
        finishing = False
        try:
            yield from self.download(path, file)
            finishing = True
            yield _Blocking(functools.partial(opened.__exit__, None, None, None))
        except BaseException as exc:
            # Stopped before the file was whole (an error, or the flow closed: no step can
            # be yielded then), it is removed now; once finishing, its own exit did that.
            if not finishing:
                opened.__exit__(type(exc), exc, exc.__traceback__)
            raise
        return b""

    # -- operations -------------------------------------------------------------------------

    def submit(
        self, scan: bytes | Path, filename: str, params: str | None, key: str
    ) -> _Flow[JobDocument]:
        """``POST /v1/jobs`` with ``Idempotency-Key: key`` on every attempt; the job. A scan
        given as a path is read from its file as it is sent, again for each attempt
        (:mod:`scanclean._upload`)."""

        def build() -> httpx.Request:
            headers = self.headers() | {"Idempotency-Key": key}
            if isinstance(scan, Path):
                return upload_request(self.url("/v1/jobs"), headers, scan, filename, params)
            files: dict[str, Any] = {"scan": (filename, scan, "application/octet-stream")}
            if params is not None:
                files["params"] = (None, params, "application/json")
            return httpx.Request("POST", self.url("/v1/jobs"), headers=headers, files=files)

        response = yield from self.exchange(build)
        if response.status_code != 202:
            raise RemoteError.from_response(response)
        job: JobDocument = response.json()
        return job

    def wait(self, job_id: str, on_job: OnJob | None) -> _Flow[JobDocument]:
        """Poll the job until it is finished; its last document."""
        interval = self.policy.poll_s
        while True:
            job: JobDocument = (yield from self.fetch(f"/v1/jobs/{job_id}")).json()
            if on_job is not None:
                on_job(job)
            if job.get("status") in FINISHED:
                return job
            yield _Pause(interval)
            interval = min(1.5 * interval, self.policy.max_poll_s)

    def labels(self, job_id: str) -> _Flow[npt.NDArray[np.uint8]]:
        response = yield from self.fetch(f"/v1/jobs/{job_id}/labels?format=npy")
        labels: npt.NDArray[np.uint8] = np.load(io.BytesIO(response.content), allow_pickle=False)
        return labels

    def denoise(
        self,
        scan: bytes | Path,
        filename: str,
        params: str | None,
        *,
        with_labels: bool,
        on_job: OnJob | None,
        save: Save | None = None,
    ) -> _Flow[Outcome]:
        """Submit, wait, download (the labels first: a result saved to a file is then the
        last step); submit again after a restart or a worker crash."""
        key = uuid.uuid4().hex
        for attempt in range(self.policy.resubmits + 1):
            submitted = yield from self.submit(scan, filename, params, f"{key}-{attempt}")
            job = yield from self.wait(submitted["id"], on_job)
            if job["status"] == "succeeded":
                labels = (yield from self.labels(job["id"])) if with_labels else None
                result = yield from self.result(job["id"], save)
                return Outcome(job, result, labels, attempt + 1)
            error = job.get("error") or {}
            if error.get("type") not in RESUBMITTABLE or attempt == self.policy.resubmits:
                break
        raise _job_failed(job)


def _job_failed(job: JobDocument) -> RemoteError:
    error = job.get("error") or {}
    problem = RemoteError.from_problem(error) if error else None
    why = str(problem) if problem else "no error given"
    return RemoteError(
        problem.kind if problem else "job-failed",
        f"job {job.get('id')} {job.get('status')}: {why}",
        status=problem.status if problem else None,
        problem=error or None,
    )


def _transient(response: httpx.Response) -> bool:
    """Whether ``response`` means "not now, retry" (:data:`_TRANSIENT`,
    :data:`_TRANSIENT_PROBLEMS`, a 507 with ``Retry-After``)."""
    if response.status_code in _TRANSIENT:
        return True
    if response.status_code == 507:
        # A full data disk refusing an upload (insufficient-storage): no job exists and the
        # server names a time to come back. Without Retry-After it is a final answer.
        return "retry-after" in response.headers
    if response.status_code != 409:  # only a conflict's body needs reading
        return False
    try:
        doc = response.json()
    except ValueError:
        return False
    return isinstance(doc, dict) and doc.get("type") in _TRANSIENT_PROBLEMS


def _retry_after(response: httpx.Response) -> float | None:
    """``Retry-After`` in seconds (delta-seconds or an HTTP date), None when absent."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        return max(0.0, parsedate_to_datetime(value).timestamp() - time.time())
    except (TypeError, ValueError):
        return None


def _scan_source(scan: Scan, filename: str | None) -> tuple[bytes | Path, str]:
    """What to upload (bytes, or the path of a file read as it is sent) and its name."""
    if isinstance(scan, bytes):
        return scan, filename or "scan.ply"
    path = Path(scan)
    return path, filename or path.name


def _params_text(params: Params) -> str | None:
    if params is None or isinstance(params, str):
        return params
    if isinstance(params, BaseModel):
        return params.model_dump_json(exclude_unset=True)
    return json.dumps(dict(params))


class _Base:
    """What :class:`Client` and :class:`AsyncClient` share: the flows of their methods."""

    def __init__(
        self, server: str, api_key: str | None, policy: RetryPolicy | None, seed: int | None
    ) -> None:
        self._flows = _Flows(server, api_key, policy or RetryPolicy(), random.Random(seed))

    def _submit_flow(
        self, scan: Scan, params: Params, filename: str | None, key: str | None
    ) -> _Flow[JobDocument]:
        data, name = _scan_source(scan, filename)
        return self._flows.submit(data, name, _params_text(params), key or uuid.uuid4().hex)

    def _denoise_flow(
        self,
        scan: Scan,
        params: Params,
        filename: str | None,
        labels: bool,
        on_job: OnJob | None,
        output: Output | None,
    ) -> _Flow[Outcome]:
        data, name = _scan_source(scan, filename)
        return self._flows.denoise(
            data, name, _params_text(params), with_labels=labels, on_job=on_job,
            save=None if output is None else _saving(output),
        )  # fmt: skip


def _saving(output: Output) -> Save:
    """Opens the file that becomes ``output`` once a download into it is whole."""
    from scanclean._files import output_file

    return functools.partial(output_file, output)


class Client(_Base):
    """Blocking client (one ``httpx.Client``; safe to share between threads).

    Parameters
    ----------
    server : str
        Base URL, e.g. ``http://scanclean:8000``.
    api_key : str, optional
        Bearer key, when the service has ``SCANCLEAN_API_KEYS``.
    policy : RetryPolicy, optional
    timeout : float
        Seconds per request (connect, read, write).
    transport : httpx.BaseTransport, optional
        For tests and proxies.
    seed : int, optional
        Seeds the jitter (reproducible waits).
    """

    def __init__(
        self,
        server: str,
        api_key: str | None = None,
        *,
        policy: RetryPolicy | None = None,
        timeout: float = 60.0,
        transport: httpx.BaseTransport | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__(server, api_key, policy, seed)
        self._http = httpx.Client(timeout=timeout, transport=transport)

    def _send(self, step: httpx.Request | _Download) -> httpx.Response:
        """The answer to ``step``, its body read into memory, or into the file of a download
        as it comes (:class:`_BrokenBody` if it breaks off)."""
        response = self._http.send(_request_of(step), stream=True)
        into = _destination(step, response)
        read = response.is_stream_consumed  # by a transport (tests, mocks)
        try:
            if into is not None:
                for chunk in response.iter_bytes():
                    into.write(chunk)
            elif not read:
                response.read()
        except httpx.TransportError as exc:
            raise _BrokenBody(exc, response, into) from exc
        finally:
            response.close()
        return response if read else _checked(response, into)

    def _run(self, flow: _Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, _Pause):
                    time.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                if isinstance(step, _Blocking):
                    try:
                        value = step.call()
                    except Exception as exc:
                        step = flow.throw(exc)
                    else:
                        step = flow.send(value)
                    continue
                try:
                    response = self._send(step)
                except httpx.TransportError as exc:
                    step = flow.throw(exc)
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            return stop.value  # type: ignore[no-any-return]
        finally:  # stopped by an error here (Ctrl-C, a full disk): a file it opens is removed
            flow.close()

    def submit(
        self,
        scan: Scan,
        *,
        params: Params = None,
        filename: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobDocument:
        """Upload a scan; the queued job. Retries reuse ``idempotency_key`` (a new one by
        default)."""
        return self._run(self._submit_flow(scan, params, filename, idempotency_key))

    def get_job(self, job_id: str) -> JobDocument:
        """The job's current document."""
        job: JobDocument = self._run(self._flows.fetch(f"/v1/jobs/{job_id}")).json()
        return job

    def wait(self, job_id: str, *, on_job: OnJob | None = None) -> JobDocument:
        """Poll until the job is finished; its final document."""
        return self._run(self._flows.wait(job_id, on_job))

    def result(self, job_id: str) -> bytes:
        """The cleaned cloud of a succeeded job, in memory (:meth:`save_result` writes a big
        one to a file instead)."""
        return self._run(self._flows.result(job_id, None))

    def save_result(self, job_id: str, output: Output) -> None:
        """Download the cleaned cloud of a succeeded job to the file ``output`` as it comes,
        never holding it whole in memory: into a temporary file beside ``output``, renamed to
        it once whole (a download that fails leaves ``output`` as it was; a FIFO, a device or
        ``-`` for standard output get it once whole). A download that breaks off is resumed
        where it stopped, as for :meth:`result`."""
        self._run(self._flows.result(job_id, _saving(output)))

    def labels(self, job_id: str) -> npt.NDArray[np.uint8]:
        """One label per input point of a succeeded job."""
        return self._run(self._flows.labels(job_id))

    def delete(self, job_id: str) -> None:
        """Cancel and delete a job."""
        flows = self._flows
        url = flows.url(f"/v1/jobs/{job_id}")
        response = self._run(
            flows.exchange(lambda: httpx.Request("DELETE", url, headers=flows.headers()))
        )
        if response.status_code != 204:
            raise RemoteError.from_response(response)

    def denoise(
        self,
        scan: Scan,
        *,
        params: Params = None,
        filename: str | None = None,
        labels: bool = True,
        on_job: OnJob | None = None,
        output: Output | None = None,
    ) -> Outcome:
        """Submit, wait and download (see the module docstring). With ``output``, the result
        goes to that file as :meth:`save_result` writes it, and ``Outcome.result`` is
        empty."""
        return self._run(self._denoise_flow(scan, params, filename, labels, on_job, output))

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


async def _write_body(response: httpx.Response, into: _Resume) -> None:
    """Write the body of ``response`` into the download ``into`` as it comes, in other threads
    about :data:`_WRITE_BYTES` at a time. What came before a transport error is written before
    it is raised on: a resumed download asks for exactly the rest."""
    batch: list[bytes] = []
    size = 0
    try:
        async for chunk in response.aiter_bytes():
            batch.append(chunk)
            size += len(chunk)
            if size >= _WRITE_BYTES:
                full, batch, size = batch, [], 0
                await asyncio.to_thread(into.write_all, full)
    except httpx.TransportError:
        await asyncio.to_thread(into.write_all, batch)
        raise
    await asyncio.to_thread(into.write_all, batch)


async def _call_off_the_loop(step: _Blocking, flow: _Flow[Any]) -> Any:
    """The value of ``step``'s call, made in a thread (raises what it raises). Cancelled
    meanwhile, the call goes on in its thread: once it is over, ``flow`` is sent its value (a
    file it opened, which the flow removes when it is closed after this) before the
    cancellation goes on."""
    call = asyncio.ensure_future(asyncio.to_thread(step.call))
    try:
        return await asyncio.shield(call)
    except asyncio.CancelledError:
        await asyncio.wait({call})
        if not call.cancelled() and call.exception() is None:
            with contextlib.suppress(Exception):  # StopIteration, or what the flow raises
                flow.send(call.result())
        raise


class AsyncClient(_Base):
    """:meth:`Client.submit`, :meth:`Client.wait` and :meth:`Client.denoise` for asyncio (one
    ``httpx.AsyncClient``; ``max_connections`` bounds the requests in flight)."""

    def __init__(
        self,
        server: str,
        api_key: str | None = None,
        *,
        policy: RetryPolicy | None = None,
        timeout: float = 60.0,
        transport: httpx.AsyncBaseTransport | None = None,
        seed: int | None = None,
        max_connections: int = 16,
    ) -> None:
        super().__init__(server, api_key, policy, seed)
        limits = httpx.Limits(max_connections=max_connections)
        self._http = httpx.AsyncClient(timeout=timeout, transport=transport, limits=limits)

    async def _send(self, step: httpx.Request | _Download) -> httpx.Response:
        """See :meth:`Client._send`. The file is emptied and written in other threads
        (:func:`_write_body`): never from the event loop, which a slow disk would stall."""
        response = await self._http.send(_request_of(step), stream=True)
        read = response.is_stream_consumed
        into = None
        try:
            if isinstance(step, _Download):  # a 200 empties the file first
                into = await asyncio.to_thread(_destination, step, response)
            if into is not None:
                await _write_body(response, into)
            elif not read:
                await response.aread()
        except httpx.TransportError as exc:
            raise _BrokenBody(exc, response, into) from exc
        finally:
            await response.aclose()
        return response if read else _checked(response, into)

    async def _run(self, flow: _Flow[T]) -> T:
        try:
            step = next(flow)
            while True:
                if isinstance(step, _Pause):
                    await asyncio.sleep(step.seconds)
                    step = flow.send(None)
                    continue
                if isinstance(step, _Blocking):
                    try:
                        value = await _call_off_the_loop(step, flow)
                    except Exception as exc:
                        step = flow.throw(exc)
                    else:
                        step = flow.send(value)
                    continue
                try:
                    response = await self._send(step)
                except httpx.TransportError as exc:
                    # httpx may report the cancellation of a request in flight (Ctrl-C) as a
                    # transport error (encode/httpx#2381): retrying it would swallow the
                    # cancellation, so a cancelled task stops here.
                    task = asyncio.current_task()
                    if task is not None and task.cancelling():
                        raise asyncio.CancelledError from exc
                    step = flow.throw(exc)
                else:
                    step = flow.send(response)
        except StopIteration as stop:
            return stop.value  # type: ignore[no-any-return]
        finally:  # stopped by an error here (Ctrl-C, a full disk): a file it opens is removed
            flow.close()

    async def submit(
        self,
        scan: Scan,
        *,
        params: Params = None,
        filename: str | None = None,
        idempotency_key: str | None = None,
    ) -> JobDocument:
        """See :meth:`Client.submit`."""
        return await self._run(self._submit_flow(scan, params, filename, idempotency_key))

    async def wait(self, job_id: str, *, on_job: OnJob | None = None) -> JobDocument:
        """See :meth:`Client.wait`."""
        return await self._run(self._flows.wait(job_id, on_job))

    async def get_job(self, job_id: str) -> JobDocument:
        """See :meth:`Client.get_job`."""
        job: JobDocument = (await self._run(self._flows.fetch(f"/v1/jobs/{job_id}"))).json()
        return job

    async def result(self, job_id: str) -> bytes:
        """See :meth:`Client.result`."""
        return await self._run(self._flows.result(job_id, None))

    async def save_result(self, job_id: str, output: Output) -> None:
        """See :meth:`Client.save_result`."""
        await self._run(self._flows.result(job_id, _saving(output)))

    async def labels(self, job_id: str) -> npt.NDArray[np.uint8]:
        """See :meth:`Client.labels`."""
        return await self._run(self._flows.labels(job_id))

    async def denoise(
        self,
        scan: Scan,
        *,
        params: Params = None,
        filename: str | None = None,
        labels: bool = True,
        on_job: OnJob | None = None,
        output: Output | None = None,
    ) -> Outcome:
        """See :meth:`Client.denoise`."""
        return await self._run(self._denoise_flow(scan, params, filename, labels, on_job, output))

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()
