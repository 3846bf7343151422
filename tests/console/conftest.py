"""Fixtures of the console's browser tests: Debian's Chromium driven by Playwright, against
real ``scanclean serve`` processes on loopback ports.

The tests skip (with the reason) when Playwright or ``/usr/bin/chromium`` is missing; CI
installs both (``.ci/run``). Screenshots of the main states go to ``$SCANCLEAN_TEST_ARTEFACTS``
(or a ``console-screenshots`` folder under pytest's tmp dir, printed at the end).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from _browser import CHROMIUM, CHROMIUM_ARGS, Server, serve

try:
    from playwright.sync_api import Browser, Page, expect, sync_playwright
except ImportError:  # pragma: no cover - CI installs it with the dev extra
    sync_playwright = None


# Module scope, not session: Playwright's sync API keeps an asyncio loop running in this
# thread while it is open, and the service tests after these run their own loops.
@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if sync_playwright is None:
        pytest.skip("playwright is not installed (pip install playwright)")
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is missing (apt-get install -y chromium)")
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="session")
def compiled_kernels() -> None:
    """Compile numba's kernels into the on-disk cache the servers load (47 s on two busy
    cores): the first job of a fresh checkout would spend its whole browser wait compiling."""
    import numpy as np

    from scanclean.core.params import DenoiseParams
    from scanclean.core.pipeline import denoise
    from scanclean.core.synthetic import make_scan

    scan = make_scan("sphere", 2000, noise=0.005, outliers=0.01, rng=np.random.default_rng(0))
    for order in (1, 2):  # both trilateral kernels (the default picks one per cloud)
        params = DenoiseParams.model_validate({"small_scale": {"trilateral_order": order}})
        denoise(scan.points, params)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, compiled_kernels: None) -> Iterator[Server]:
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
    # Generous waits: CI machines run these beside other work, and SwiftShader draws on the CPU.
    tab.set_default_timeout(30_000)
    expect.set_options(timeout=20_000)
    errors: list[str] = []
    tab.on("pageerror", lambda exc: errors.append(str(exc)))
    yield tab
    context.close()
    assert not errors, errors


_ARTEFACTS: list[Path] = []


def pytest_terminal_summary(terminalreporter: Any) -> None:
    for folder in _ARTEFACTS:
        terminalreporter.write_line(f"console screenshots: {folder}")
