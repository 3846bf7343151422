"""``scanclean serve``: run the service under uvicorn."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from types import FrameType

from pydantic import ValidationError

from scanclean.service.settings import Settings


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="scanclean serve",
        description="Run the scanclean REST service. Flags override the SCANCLEAN_* "
        "environment variables.",
    )
    p.add_argument("--host", help="bind address (SCANCLEAN_HOST)")
    p.add_argument("--port", type=int, help="TCP port (SCANCLEAN_PORT)")
    p.add_argument("--workers", type=int, help="worker processes (SCANCLEAN_WORKERS)")
    return p


def serve_main(argv: list[str]) -> int:
    """Parse ``--host --port --workers``, build the app and serve it until stopped.

    Returns
    -------
    int
        Exit status: 0 after a clean shutdown, 2 for invalid settings (each named on stderr).
    """
    import uvicorn

    from scanclean.service.app import create_app
    from scanclean.service.logs import configure_logging, uvicorn_log_config

    args = _parser().parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        for err in exc.errors():
            name = "SCANCLEAN_" + "_".join(str(p) for p in err["loc"]).upper()
            print(f"scanclean serve: {name}: {err['msg']}", file=sys.stderr)
        return 2
    configure_logging(settings.log_level)
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,
        timeout_graceful_shutdown=max(1, int(settings.shutdown_grace_s)),
        lifespan="on",
    )

    class DrainingServer(uvicorn.Server):
        """Stops admitting jobs (503 draining) the moment a stop signal arrives, while
        uvicorn still finishes the requests in flight."""

        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            store = getattr(app.state, "store", None)
            if store is not None:
                store.draining = True
            super().handle_exit(sig, frame)

    # uvicorn (>= 0.29) re-raises the stop signal after its graceful shutdown, so that the
    # handler installed before it runs; with a no-op one the process then exits with status 0
    # (not 143), as a supervisor expects of a clean stop. Skipped where that is impossible.
    with contextlib.suppress(ValueError):  # not the main thread
        signal.signal(signal.SIGTERM, lambda signum, frame: None)
    DrainingServer(config).run()
    return 0
