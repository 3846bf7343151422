"""A cut-off for uploads in progress: set once from any thread, awaited beside each body chunk.

A stopping server must answer the uploads it is still receiving itself. uvicorn cancels the
requests still open once its graceful shutdown timeout is over, and a cancelled upload that
had sent no response got uvicorn's plain-text ``500 Internal Server Error``. The store sets a
:class:`Cutoff` when the drain begins (an upload for a new job can no longer be admitted) and
another when it is over (the server is about to stop); :func:`service.uploads.receive_upload`
waits for it beside each chunk and ends the upload with its problem, so the client gets a
``503 draining`` and the half-received folder is removed before uvicorn cancels anything.
"""

from __future__ import annotations

import asyncio
import contextlib

from scanclean.service.errors import ServiceError


class Cutoff:
    """Ends every upload waiting on it with one problem, from the moment :meth:`trip` is called.

    :meth:`trip` may be called from any thread and from a signal handler; :meth:`wait` from
    the event loop (of any number of loops). No lock is taken: a signal handler runs in the
    event loop's thread, between two of its steps, and would wait for ever on a lock that
    thread held when the signal came.
    """

    def __init__(self) -> None:
        self._error: ServiceError | None = None
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = set()

    @property
    def error(self) -> ServiceError | None:
        """The problem uploads end with, once tripped."""
        return self._error

    def trip(self, error: ServiceError) -> None:
        """End the uploads waiting now and every later one with ``error`` (the first call wins;
        later calls change nothing)."""
        if self._error is not None:
            return
        self._error = error  # before the waiters are read: one added later sees it
        for loop, future in list(self._waiters):  # one step of the interpreter: a snapshot
            with contextlib.suppress(RuntimeError):  # that loop is closed: nothing waits there
                loop.call_soon_threadsafe(_wake, future)

    async def wait(self) -> ServiceError:
        """The problem, once :meth:`trip` has been called (at once if it has been)."""
        if self._error is None:
            loop = asyncio.get_running_loop()
            entry = (loop, loop.create_future())
            self._waiters.add(entry)
            try:
                if self._error is None:  # else tripped before the add, without waking it
                    await entry[1]
            finally:
                self._waiters.discard(entry)
        assert self._error is not None  # set before any waiter is woken
        return self._error


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)
