"""Connection limits for uvicorn: a cap on open connections and a deadline for request heads.

uvicorn closes idle keep-alive connections (``timeout_keep_alive``) but holds a connection that
never sends a complete request head for ever, and accepts connections until the process runs
out of file descriptors (after which every ``accept`` logs a traceback). This protocol, a
subclass of uvicorn's h11 one, adds:

* a **head deadline**: a connection must send a whole request line and headers within
  ``header_timeout_s`` of opening (or of starting its next request);
* a **connection cap** (``max_connections``, kept below the open-file limit): a connection
  over the cap first evicts the longest-idle connection (no request in progress); when every
  connection is busy the newcomer gets a short 503 problem and is closed. So a pile of idle or
  half-open sockets cannot lock out ``/healthz``.
* a **problem for malformed requests**: what h11 cannot parse (request line, header syntax,
  framing) gets 400 ``malformed-request`` as ``application/problem+json``, not uvicorn's
  plain-text "Invalid HTTP request received."; such a request never reaches the app.

Body timeouts are enforced where bodies are read (:mod:`service.uploads`).
"""

from __future__ import annotations

import asyncio
import json
import logging
import resource
import time
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from scanclean.service.metrics import Metrics
from scanclean.service.problems import problem

log = logging.getLogger("scanclean.service")

#: File descriptors kept for everything but client sockets (job files, worker pipes, logs).
_RESERVED_FDS = 64
#: Listen backlog. asyncio accepts up to this many sockets in one burst before any of them
#: reaches the protocol (where the cap applies), so the cap leaves room for such bursts.
LISTEN_BACKLOG = 64


def connection_cap(configured: int, workers: int) -> int:
    """``configured``, lowered to fit under the open-file limit (``RLIMIT_NOFILE``) with room
    for one accept burst, the worker pipes and the job files."""
    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        return configured
    # two bursts: under load the loop may accept again before the last burst's protocols ran
    room = soft - _RESERVED_FDS - 2 * LISTEN_BACKLOG - 4 * workers
    return max(8, min(configured, room))


def _over_limit_response() -> bytes:
    body = json.dumps(
        {
            "type": "/problems/overloaded",
            "title": "Service overloaded",
            "status": 503,
            "detail": "too many open connections; retry shortly",
        }
    ).encode()
    head = (
        "HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\n"
        f"content-length: {len(body)}\r\nretry-after: 1\r\nconnection: close\r\n\r\n"
    )
    return head.encode() + body


def _malformed_request_events() -> list[h11.Event]:
    body = json.dumps(
        problem(
            "malformed-request",
            "the request is not valid HTTP/1.1: its request line, a header or its framing "
            "could not be parsed",
        )
    ).encode()
    headers = [
        (b"content-type", b"application/problem+json"),
        (b"content-length", str(len(body)).encode()),
        (b"connection", b"close"),
    ]
    return [
        h11.Response(status_code=400, headers=headers, reason=b"Bad Request"),
        h11.Data(data=body),
        h11.EndOfMessage(),
    ]


def limited_protocol(
    *, max_connections: int, header_timeout_s: float, metrics: Metrics
) -> type[H11Protocol]:
    """An h11 protocol class enforcing these limits (give it to ``uvicorn.Config(http=...)``)."""

    class LimitedH11Protocol(H11Protocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._head_timer: asyncio.TimerHandle | None = None
            self.last_active = time.monotonic()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            if len(self.connections) >= max_connections and not self._evict_idle():
                metrics.connections_closed.labels("over-limit").inc()
                transport.write(_over_limit_response())
                transport.close()
                self.transport = transport
                self.flow = None  # type: ignore[assignment]
                return
            super().connection_made(transport)
            self._arm_head_timer()

        def _evict_idle(self) -> bool:
            idle = [c for c in self.connections if getattr(c, "is_idle", lambda: False)()]
            if not idle:
                return False
            victim = min(idle, key=lambda c: getattr(c, "last_active", 0.0))
            metrics.connections_closed.labels("idle-evicted").inc()
            victim.transport.close()
            self.connections.discard(victim)
            return True

        def is_idle(self) -> bool:
            """No request in progress (waiting for a head, or between requests)."""
            in_progress = self.cycle is not None and not self.cycle.response_complete
            return not in_progress and self.conn.their_state in (h11.IDLE, h11.DONE)

        def data_received(self, data: bytes) -> None:
            self.last_active = time.monotonic()
            super().data_received(data)
            if self.conn.their_state is h11.IDLE:
                if self._head_timer is None:  # started a head: it must finish in time
                    self._arm_head_timer()
            else:
                self._cancel_head_timer()

        def send_400_response(self, msg: str) -> None:
            # uvicorn calls this when h11 cannot parse what the client sent (msg is its own
            # "Invalid HTTP request received.", already logged).
            try:
                answer = b"".join(self.conn.send(e) or b"" for e in _malformed_request_events())
            except h11.LocalProtocolError:  # an answer to an earlier request is under way
                answer = b""
            self.transport.write(answer)
            self.transport.close()

        def on_response_complete(self) -> None:
            self.last_active = time.monotonic()
            super().on_response_complete()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_head_timer()
            if self.flow is None:  # refused in connection_made
                return
            super().connection_lost(exc)

        def _arm_head_timer(self) -> None:
            self._cancel_head_timer()
            self._head_timer = self.loop.call_later(header_timeout_s, self._head_timed_out)

        def _cancel_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timed_out(self) -> None:
            self._head_timer = None
            if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
                in_progress = self.cycle is not None and not self.cycle.response_complete
                if not in_progress:
                    metrics.connections_closed.labels("header-timeout").inc()
                    self.transport.close()

    return LimitedH11Protocol
