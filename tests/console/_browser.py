"""Helpers of the console's browser tests: where Chromium and the bunny are, and a real
``scanclean serve`` on a loopback port (named apart from ``conftest`` so test modules and
``bench_viewer.py`` can import it without clashing with tests/service's conftest)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[2]
BUNNY = REPO.parent / "shared/data/scans/stanford_bunny/raw/bun045.ply"
CHROMIUM = Path("/usr/bin/chromium")
#: Headless, offline, software WebGL (SwiftShader): the same pixels on any machine.
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--headless",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
]


@dataclass
class Server:
    """A running ``scanclean serve``."""

    url: str
    proc: subprocess.Popen[bytes]
    log: Path

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kwargs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def serve(tmp: Path, **env: str) -> Iterator[Server]:
    """Run ``python -m scanclean serve`` with ``SCANCLEAN_*`` overrides until the generator
    is closed (then SIGTERM, and the log on failure)."""
    port = free_port()
    log = tmp / "server.log"
    environ = os.environ | {"SCANCLEAN_DATA_DIR": str(tmp / "data"), "SCANCLEAN_WORKERS": "1"}
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "scanclean", "serve", "--host", "127.0.0.1", f"--port={port}"],
            env=environ | env,
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    server = Server(f"http://127.0.0.1:{port}", proc, log)
    try:
        deadline = time.monotonic() + 60
        while True:
            assert proc.poll() is None, log.read_text()
            try:
                if httpx.get(server.url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "server not ready:\n" + log.read_text()
            time.sleep(0.1)
        yield server
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
