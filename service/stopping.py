"""Stop signals of ``scanclean serve``: drain the job store first, then stop uvicorn.

The signal handler runs in the main thread, which is the event loop's thread, between two of
its bytecodes. Whatever lock that thread holds at that moment (the job store's, a logging
handler's, the one ``threading.Thread.start`` takes) the handler must not wait for: it would
wait for ever for its own thread. So the handler only does what takes no lock
(:meth:`JobStore.request_drain`: the store refuses new jobs and ``/readyz`` says draining from
the signal on) and hands the rest to a thread started before any handler is installed, through
a :class:`queue.SimpleQueue`, whose ``put`` is documented as safe to call re-entrantly.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import threading
from collections.abc import Iterator
from types import FrameType

import uvicorn
from fastapi import FastAPI

from scanclean.service.jobs import JobStore
from scanclean.service.settings import Settings

#: Seconds uvicorn waits for responses beyond the grace period before it cuts connections.
ANSWER_MARGIN_S = 5

#: What a signal asks of the relay thread (``None``: end it).
_DRAIN = "drain"
_HURRY = "hurry"


class DrainingServer(uvicorn.Server):
    """Drains on a stop signal before uvicorn stops: while the running jobs get the
    grace period the server keeps listening, so new jobs get 503 ``draining`` and
    ``/readyz`` says so (a load balancer takes the instance out instead of meeting
    refused connections), and waiting clients get their answers; uvicorn's own stop
    follows once the drain is over. Ctrl-C once more (a second SIGINT) ends the grace
    period at once: the running jobs are stopped and queued again, as when it runs out.
    A repeated SIGTERM changes nothing: supervisors and scripts repeat it without
    meaning to cut jobs short.

    Parameters
    ----------
    config : uvicorn.Config
    app : FastAPI
        The app of ``config``, whose lifespan puts its :class:`JobStore` in ``app.state``.
    settings : Settings
        Its settings (the grace period).
    """

    def __init__(self, config: uvicorn.Config, app: FastAPI, settings: Settings) -> None:
        super().__init__(config)
        self._app = app
        self._settings = settings
        self._asks: queue.SimpleQueue[str | None] = queue.SimpleQueue()

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        """uvicorn's handlers (:meth:`handle_exit`) for the block, with the thread that
        carries out what they ask running before the first of them is installed."""
        relay = threading.Thread(target=self._relay, name="stop-signals", daemon=True)
        relay.start()
        try:
            with super().capture_signals():
                yield
        finally:
            self._asks.put(None)

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        """The handler of SIGTERM and SIGINT: takes no lock, starts no thread, logs nothing
        (see the module's docstring); :meth:`_relay` does the rest."""
        store = getattr(self._app.state, "store", None)
        if store is None:  # not started yet (or gone): nothing to drain
            super().handle_exit(sig, frame)
        elif not store.draining:
            store.request_drain()  # the grace period starts now, at the signal
            self._asks.put(_DRAIN)
        elif sig == signal.SIGINT:
            self._asks.put(_HURRY)

    def _relay(self) -> None:
        """Carry out what the signal handler asked, in order, until told to end."""
        while (ask := self._asks.get()) is not None:
            store: JobStore = self._app.state.store
            if ask == _DRAIN:
                store.begin_drain()
                threading.Thread(
                    target=self._stop_when_drained, args=(store,), name="stop", daemon=True
                ).start()
            else:
                store.hurry()

    def _stop_when_drained(self, store: JobStore) -> None:
        # Bounded, so that a drain that hangs cannot keep the process up for ever.
        store.wait_drained(self._settings.shutdown_grace_s + ANSWER_MARGIN_S)
        # Uploads still being received are answered 503 by the app now (the drain's end
        # did so already unless the drain hung): uvicorn's shutdown would cancel them
        # after its margin, and uvicorn answers a cancelled request with a plain 500.
        store.end_uploads()
        self.should_exit = True  # read by uvicorn's main loop every 0.1 s
