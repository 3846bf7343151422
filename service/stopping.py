"""Stop signals of ``scanclean serve``: drain the job store first, then stop uvicorn."""

from __future__ import annotations

import signal
import threading
from types import FrameType

import uvicorn
from fastapi import FastAPI

from scanclean.service.jobs import JobStore
from scanclean.service.settings import Settings

#: Seconds uvicorn waits for responses beyond the grace period before it cuts connections.
ANSWER_MARGIN_S = 5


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

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        store = getattr(self._app.state, "store", None)
        if store is None:  # not started yet (or gone): nothing to drain
            super().handle_exit(sig, frame)
        elif store.draining:
            if sig == signal.SIGINT:
                store.hurry()
        else:
            store.begin_drain()
            threading.Thread(
                target=self._stop_when_drained, args=(store,), name="stop", daemon=True
            ).start()

    def _stop_when_drained(self, store: JobStore) -> None:
        # Bounded, so that a drain that hangs cannot keep the process up for ever.
        store.wait_drained(self._settings.shutdown_grace_s + ANSWER_MARGIN_S)
        # Uploads still being received are answered 503 by the app now (the drain's end
        # did so already unless the drain hung): uvicorn's shutdown would cancel them
        # after its margin, and uvicorn answers a cancelled request with a plain 500.
        store.end_uploads()
        self.should_exit = True  # read by uvicorn's main loop every 0.1 s
