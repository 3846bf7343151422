"""Fixtures of the console's browser tests: Debian's Chromium driven by Playwright, against
real ``scanclean serve`` processes on loopback ports.

The tests skip (with the reason) when Playwright or ``/usr/bin/chromium`` is missing; CI
installs both (``.ci/run``). Screenshots of the main states go to ``$SCANCLEAN_TEST_ARTEFACTS``
(or a ``console-screenshots`` folder under pytest's tmp dir, printed at the end).
"""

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
import pytest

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

try:
    from playwright.sync_api import Browser, Page, sync_playwright
except ImportError:  # pragma: no cover - CI installs it with the dev extra
    sync_playwright = None


@dataclass
class Server:
    """A running ``scanclean serve``."""

    url: str
    proc: subprocess.Popen[bytes]
    log: Path

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kwargs)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def serve(tmp: Path, **env: str) -> Iterator[Server]:
    """Run ``python -m scanclean serve`` with ``SCANCLEAN_*`` overrides until the generator
    is closed (then SIGTERM, and the log on failure)."""
    port = _free_port()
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


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    if sync_playwright is None:
        pytest.skip("playwright is not installed (pip install playwright)")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install -y chromium)")
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """The service as shipped: open (no keys), console on."""
    yield from serve(tmp_path_factory.mktemp("console-server"))


@pytest.fixture(scope="module")
def guarded_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """With an API key and a 1 MB upload cap (the bunny scan is 2 MB)."""
    yield from serve(
        tmp_path_factory.mktemp("console-guarded"),
        SCANCLEAN_API_KEYS="s3cret-key",
        SCANCLEAN_MAX_UPLOAD_BYTES="1000000",
    )


@pytest.fixture(scope="session")
def artefacts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Folder for the screenshots."""
    given = os.environ.get("SCANCLEAN_TEST_ARTEFACTS")
    folder = Path(given) if given else tmp_path_factory.mktemp("console-screenshots")
    folder.mkdir(parents=True, exist_ok=True)
    _ARTEFACTS.append(folder)
    return folder


@pytest.fixture
def page(browser: Browser) -> Iterator[Page]:
    """A fresh tab (own storage), 1400 x 1000, failing the test on any script error."""
    context = browser.new_context(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    tab = context.new_page()
    errors: list[str] = []
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    yield tab
    context.close()
    assert not errors, errors


_ARTEFACTS: list[Path] = []


def pytest_terminal_summary(terminalreporter: Any) -> None:
    for folder in _ARTEFACTS:
        terminalreporter.write_line(f"console screenshots: {folder}")
