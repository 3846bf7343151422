"""The console as HTTP: the page, its policy, the vendored three.js, and the switch."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import httpx

from scanclean.service.app import create_app
from scanclean.service.settings import Settings


def get(path: str, **settings: Any) -> httpx.Response:
    """GET ``path`` from an app built with ``settings`` (in-process; these routes need no
    job store)."""

    async def fetch() -> httpx.Response:
        app = create_app(Settings(**settings))
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as client:
            return await client.get(path)

    return asyncio.run(fetch())


def test_page_and_vendored_three_are_served(tmp_path: Path) -> None:
    page = get("/", data_dir=tmp_path)
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    csp = page.headers["content-security-policy"]
    assert "default-src 'self'" in csp
    assert "'sha256-" in csp  # the import map, by hash; no other inline script
    core = get("/static/vendor/three/three.core.js", data_dir=tmp_path)
    assert core.status_code == 200
    assert "const REVISION = '187';" in core.text
    assert "The MIT License" in get("/static/vendor/three/LICENSE", data_dir=tmp_path).text
    assert "/" not in get("/openapi.json", data_dir=tmp_path).json()["paths"]


def test_console_can_be_turned_off(tmp_path: Path) -> None:
    for path in ("/", "/static/js/main.js"):
        r = get(path, data_dir=tmp_path, console=False)
        assert r.status_code == 404, path
        assert r.headers["content-type"].startswith("application/problem+json")
