"""``scanclean serve --example``: the README's first command leaves a station-ready server."""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

import httpx
import pytest

from scanclean import core

sys.path.insert(0, str(Path(__file__).resolve().parent / "service"))
from _svc import LiveServer

pytestmark = pytest.mark.slow


def test_serve_example_cleans_the_example_through_its_api_and_says_where_to_look(
    tmp_path: Path,
) -> None:
    server = LiveServer(tmp_path / "data", tmp_path / "server.log", args=("--example",))
    try:
        server.start(ready_timeout=120)
        deadline = time.monotonic() + 120
        while "console:" not in server.log.read_text() and time.monotonic() < deadline:
            time.sleep(0.2)
        log = server.log.read_text()
        assert f"console:  {server.url}/" in log
        job_id = re.search(r"the bundled example is job (\S+): succeeded", log)
        assert job_id is not None, log[-2000:]
        job = httpx.get(f"{server.url}/v1/jobs/{job_id[1]}").json()
        assert job["status"] == "succeeded"
        assert job["stats"]["counts"]["input"] == core.read_ply(core.example_path()).vertex_count
        # the printed curl works as printed (same URL, same file)
        curl = re.search(r"curl -fsS -F scan=@(\S+) -o example.clean.ply (\S+)", log)
        assert curl is not None
        assert Path(curl[1]) == core.example_path()
        with open(curl[1], "rb") as scan:
            answer = httpx.post(curl[2], files={"scan": scan}, timeout=120)
        assert answer.status_code == 200
        assert answer.content.startswith(b"ply\n")
        assert (page := httpx.get(f"{server.url}/")).status_code == 200
        assert "text/html" in page.headers["content-type"]
    finally:
        assert server.stop() == 0
