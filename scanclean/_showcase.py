"""``scanclean serve --example``: a station-ready server with the bundled example already cleaned.

The server starts as ``scanclean serve`` would; a background thread waits until it answers,
submits the bundled example scan through the public API (the station client,
:mod:`scanclean.client`), waits for the job, and prints on stderr where to look: the console
page, the job, and a ``curl`` a station would run. The server keeps running until stopped.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable

import httpx

from scanclean import core

#: How long the thread waits for the server to answer (the first start compiles kernels).
READY_TIMEOUT_S = 300.0


def serve_with_example(argv: list[str], serve_main: Callable[..., int | None]) -> int:
    """Run ``serve_main(argv)`` and, once it answers, clean the bundled example through it.

    Parameters
    ----------
    argv : list of str
        ``scanclean serve`` arguments without ``--example`` (``--host``/``--port`` are read
        here too, to know where the server listens; else ``SCANCLEAN_HOST``/``PORT``).
    serve_main : callable
        The service's entry point, ``serve_main(argv, on_listen=...)`` (blocks until the
        server stops).
    """
    from scanclean.service.settings import Settings

    known, _ = _where(argv)
    settings = Settings(**{k: v for k, v in vars(known).items() if v is not None})
    host = "127.0.0.1" if settings.host in ("0.0.0.0", "::", "") else settings.host
    base = f"http://{host}:{settings.port}"
    key = settings.api_keys[0] if settings.api_keys else None
    client = threading.Thread(target=_showcase, args=(base, key), name="example", daemon=True)
    # Only once this server holds its port: started before, it could find another server
    # there and clean the example through that one while this one fails to start.
    return serve_main(argv, on_listen=client.start) or 0


def _where(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--host")
    parser.add_argument("--port", type=int)
    return parser.parse_known_args(argv)


def _showcase(base: str, key: str | None) -> None:
    """Wait for the server, submit the example, print the pointers (never raises)."""
    from scanclean.client import Client, RemoteError

    try:
        if not _wait_until_up(base):
            _say(f"the server at {base} did not answer within {READY_TIMEOUT_S:.0f} s")
            return
        example = core.example_path()
        with Client(base, api_key=key) as client:
            job = client.wait(client.submit(example)["id"])
        counts = (job.get("stats") or {}).get("counts") or {}
        _say(
            f"the bundled example is job {job['id']}: {job['status']}, "
            f"{counts.get('input', '?')} points in, {counts.get('kept', '?')} kept\n"
            f"  console:  {base}/   (upload a scan, tune parameters, compare in 3D)\n"
            f"  the job:  {base}/v1/jobs/{job['id']}\n"
            f"  a station would run:\n"
            f"    curl -fsS{_auth_flag(key)} -F scan=@{example} -o example.clean.ply "
            f"{base}/v1/denoise\n"
            "  Ctrl-C stops the server."
        )
    except (RemoteError, httpx.HTTPError, OSError) as exc:
        _say(f"could not clean the bundled example through {base}: {exc}")


def _wait_until_up(base: str) -> bool:
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/readyz", timeout=2.0).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    return False


def _auth_flag(key: str | None) -> str:
    return ' -H "Authorization: Bearer $SCANCLEAN_API_KEY"' if key else ""


def _say(text: str) -> None:
    print(f"scanclean serve --example: {text}", file=sys.stderr, flush=True)
