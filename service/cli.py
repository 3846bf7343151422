"""``scanclean serve``: run the service under uvicorn."""

from __future__ import annotations

import argparse
import contextlib
import signal
import socket
import sys
from collections.abc import Callable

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
    # Handled by `scanclean serve` before it calls serve_main (scanclean._showcase); listed
    # here so that --help shows it. Absent from the namespace unless given.
    p.add_argument(
        "--example",
        action="store_true",
        default=argparse.SUPPRESS,
        help="once the server answers, clean the bundled example through it and print the "
        "console's URL, the job's and a curl to try",
    )
    return p


def serve_main(argv: list[str], on_listen: Callable[[], None] | None = None) -> int:
    """Parse ``--host --port --workers``, build the app and serve it until stopped.

    Parameters
    ----------
    argv : list of str
    on_listen : callable, optional
        Called once the port is bound and the data folder is free, before the app starts
        (``serve --example`` then starts its client, which must not find another server).

    Returns
    -------
    int
        Exit status: 0 after a clean shutdown, 1 when it cannot start (port in use, data
        folder held by another server or not writable: said on stderr, before anything
        started), 2 for invalid settings (each named on stderr).
    """
    import uvicorn

    from scanclean.service.app import create_app
    from scanclean.service.connections import LISTEN_BACKLOG, connection_cap, limited_protocol
    from scanclean.service.logs import configure_logging, uvicorn_log_config
    from scanclean.service.stopping import ANSWER_MARGIN_S, DrainingServer

    args = _parser().parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        for err in exc.errors():
            name = "SCANCLEAN_" + "_".join(str(p) for p in err["loc"]).upper()
            print(f"scanclean serve: {name}: {err['msg']}", file=sys.stderr)
        return 2
    try:
        listener = _claim(settings)
    except _CannotStartError as exc:
        print(f"scanclean serve: {exc}", file=sys.stderr)
        return 1
    if on_listen is not None:
        on_listen()
    configure_logging(settings.log_level)
    app = create_app(settings)
    max_connections = connection_cap(settings.max_connections, settings.workers)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,
        http=limited_protocol(
            max_connections=max_connections,
            header_timeout_s=settings.header_timeout_s,
            metrics=app.state.metrics,
        ),
        timeout_keep_alive=max(1, round(settings.keep_alive_timeout_s)),
        backlog=LISTEN_BACKLOG,
        # uvicorn stops only once the store's drain is over (DrainingServer): the requests
        # still open then (answers to waiting clients, downloads) get this margin, so the
        # process exits within the grace period + the margin.
        timeout_graceful_shutdown=ANSWER_MARGIN_S,
        lifespan="on",
    )

    # uvicorn (>= 0.29) re-raises the stop signal after its graceful shutdown, so that the
    # handler installed before it runs; with a no-op one the process then exits with status 0
    # (not 143), as a supervisor expects of a clean stop. Ctrl-C (SIGINT) is the same request
    # from a terminal: re-raised, it became a KeyboardInterrupt that the CLI reported as
    # "error: interrupted" (exit 130) after a clean shutdown. Skipped where impossible.
    with contextlib.suppress(ValueError):  # not the main thread
        for stop in (signal.SIGTERM, signal.SIGINT):
            signal.signal(stop, lambda signum, frame: None)
    with listener:
        DrainingServer(config, app, settings).run(sockets=[listener])
    return 0


class _CannotStartError(Exception):
    """What keeps the server from starting, for one line on stderr."""


def _claim(settings: Settings) -> socket.socket:
    """Bind the port and check that the data folder is free, before anything starts.

    uvicorn would bind the port only after the app's start-up, which takes the data folder
    (:func:`service.jobfiles.exclusive_data_dir`: taken again there, for good; a race in
    between fails that start-up instead) and starts the workers.

    Raises
    ------
    _CannotStartError
        The folder is another server's or cannot be used, or the port cannot be bound.
    """
    from scanclean.service import jobfiles

    # The port first: checking the folder creates it when missing, and a server that cannot
    # listen must leave no trace (a typo'd DATA_DIR became an empty folder).
    try:
        listener = _listen(settings.host, settings.port)
    except OSError as exc:
        raise _CannotStartError(str(exc.strerror)) from None
    try:
        with jobfiles.exclusive_data_dir(settings.data_dir):
            pass
    except (jobfiles.DataDirInUseError, OSError) as exc:
        listener.close()
        if isinstance(exc, jobfiles.DataDirInUseError):
            raise _CannotStartError(str(exc)) from None
        raise _CannotStartError(
            f"cannot use the data folder {settings.data_dir} (SCANCLEAN_DATA_DIR): "
            f"{exc.strerror or exc}"
        ) from None
    return listener


def _listen(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``host:port``, as uvicorn would bind it (IPv6 for a host with a
    colon; ``SO_REUSEADDR``, so a restart does not wait for old connections to time out).

    Raises
    ------
    OSError
        With ``strerror`` naming the address (in use, not available, not permitted).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        where = f"[{host}]:{port}" if family == socket.AF_INET6 else f"{host}:{port}"
        raise OSError(exc.errno, f"cannot listen on {where}: {exc.strerror or exc}") from exc
    return sock
