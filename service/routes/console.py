"""The operator console: one static page at ``/`` and its files under ``/static/``.

The page is a client of the public API and nothing else: it holds no server-side state, sends
the operator's API key with every API call and gets the same answers (401, 413, 503, ...) as
any other client. The files are packaged with the service (no CDN, no build step), three.js
included (``static/vendor/three``). ``SCANCLEAN_CONSOLE=false`` leaves all of it out.
"""

from __future__ import annotations

import base64
import hashlib
import re
from functools import cache
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
_INLINE_SCRIPT = re.compile(r"<script[^>]*>(.*?)</script>", re.DOTALL)


@cache
def _page() -> tuple[str, str]:
    """The page and its Content-Security-Policy (read once per process).

    The only inline script is the import map (browsers do not load external ones), so the
    policy allows exactly that script by its hash and everything else from this origin only.
    """
    html = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    hashes = " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in _INLINE_SCRIPT.findall(html)
        if body.strip()
    )
    csp = (
        f"default-src 'self'; script-src 'self' {hashes}; style-src 'self'; "
        "img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'"
    )
    return html, csp


async def _index() -> HTMLResponse:
    html, csp = _page()
    return HTMLResponse(
        html,
        headers={
            "Content-Security-Policy": csp,
            "Cache-Control": "no-cache",
            "X-Content-Type-Options": "nosniff",
        },
    )


def install_console(app: FastAPI) -> None:
    """Serve the console at ``/`` and its files at ``/static/`` (left out of the schema)."""
    app.add_api_route("/", _index, methods=["GET"], include_in_schema=False)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="console-static")
