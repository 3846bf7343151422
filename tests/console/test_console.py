"""The operator console in a real browser (Chromium via Playwright) against real servers.

Each test asserts on what a person sees (text next to a control, pixels of the canvas) and
compares it with what the API itself answers. Screenshots of the main states are saved (see
``conftest.artefacts``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _browser import BUNNY, Server

pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
from playwright.sync_api import FileChooser, Page, expect

from scanclean.core.plyio import read_ply

pytestmark = pytest.mark.slow
DATA = Path(__file__).resolve().parents[1] / "data"

#: Reads the canvas back: pixels off the background colour (that of the ``.viewer`` box,
#: #14181d) ("lit"), removed-red ones, and a hash of them all.
CANVAS_PIXELS = """() => {
  const canvas = document.getElementById("canvas");
  const copy = document.createElement("canvas");
  copy.width = canvas.width;
  copy.height = canvas.height;
  const g = copy.getContext("2d");
  g.drawImage(canvas, 0, 0);
  const d = g.getImageData(0, 0, copy.width, copy.height).data;
  let lit = 0, red = 0, hash = 0;
  for (let i = 0; i < d.length; i += 4) {
    const [r, gr, b] = [d[i], d[i + 1], d[i + 2]];
    if (Math.abs(r - 0x14) + Math.abs(gr - 0x18) + Math.abs(b - 0x1d) > 30) lit++;
    if (r > 200 && gr < 100 && b < 130) red++;
    hash = (hash * 31 + r + 7 * gr + 13 * b) | 0;
  }
  return { lit, red, hash, total: d.length / 4 };
}"""


SMALL_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
    "property float z\nend_header\n0 0 0\n"
)


def shoot(page: Page, folder: Path, name: str) -> None:
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=folder / f"{name}.png")


def pixels(page: Page) -> dict[str, int]:
    page.wait_for_timeout(150)  # frames are drawn on the next animation frame
    result: dict[str, int] = page.evaluate(CANVAS_PIXELS)
    return result


def viewer_data(page: Page) -> dict[str, str]:
    data: dict[str, str] = page.eval_on_selector("#viewer", "e => ({ ...e.dataset })")
    return data


def open_console(page: Page, server: Server, query: str = "") -> None:
    page.goto(server.url + "/" + query)
    page.wait_for_selector("body[data-ready=true]")


def pick(page: Page, path: Path | dict[str, Any]) -> None:
    page.set_input_files("#scan-file", path)  # type: ignore[arg-type]


def ply_file(name: str, text: str) -> dict[str, Any]:
    return {"name": name, "mimeType": "application/octet-stream", "buffer": text.encode()}


# ---- in the browser ----------------------------------------------------------------------


def test_bunny_job_end_to_end(page: Page, server: Server, artefacts: Path) -> None:
    """Pick the bunny, change k, submit, watch it finish; the panel, the canvas and the
    downloads agree with the API."""
    open_console(page, server)
    assert pixels(page)["lit"] == 0  # nothing picked: the measure below can fail
    pick(page, BUNNY)
    page.wait_for_selector("#viewer[data-state=input]")
    expect(page.locator("#scan-info")).to_contain_text("40,097 points")
    picked = pixels(page)
    assert 0.02 * picked["total"] < picked["lit"] < 0.5 * picked["total"], picked
    shoot(page, artefacts, "01-picked")

    page.click("text=Stage 2: small-scale noise")
    page.fill("#p-small_scale-k", "16")
    page.click("#submit")
    status = page.locator("#job-status")
    expect(status).to_have_attribute("data-status", "succeeded", timeout=90_000)
    page.wait_for_selector("#viewer[data-state=result]")
    expect(page.locator("#upload-progress")).to_have_attribute("value", "1")
    shoot(page, artefacts, "02-result-side-by-side")

    job_id = page.get_attribute("#job", "data-job-id")
    with server.client() as client:
        job = client.get(f"/v1/jobs/{job_id}").json()
        result = client.get(f"/v1/jobs/{job_id}/result").content
    counts = job["stats"]["counts"]
    assert job["params"]["small_scale"]["k"] == 16
    for name in ("input", "kept", "outlier", "invalid", "segments"):
        shown = page.text_content(f"td[data-count='{name}']")
        assert shown is not None
        assert int(shown.replace(",", "")) == counts[name], name
    expect(page.locator("#p-small_scale-k-resolved")).to_have_text("Last run used: 16")
    spacing = job["resolved_params"]["large_scale"]["radius"]
    assert page.text_content("#p-large_scale-radius-resolved") == (
        f"Last run used: {float(f'{spacing:.6g}')}"
    )

    data = viewer_data(page)
    assert data["inputStride"] == data["resultStride"] == "1"
    assert int(data["inputDrawn"]) == counts["kept"] + counts["outlier"]  # every finite point
    assert int(data["resultDrawn"]) == job["stats"]["output_points"] == counts["kept"]
    assert counts["outlier"] > 0

    side = pixels(page)
    assert 0.02 * side["total"] < side["lit"] < 0.5 * side["total"], side  # not blank
    page.click("#toggle")
    assert page.input_value("#view-mode") == "input"
    before = pixels(page)
    shoot(page, artefacts, "03-input-only")
    page.keyboard.press("t")
    assert page.input_value("#view-mode") == "result"
    after = pixels(page)
    shoot(page, artefacts, "04-cleaned-only")
    assert page.text_content("#caption-left") == "Cleaned"
    assert page.text_content("#caption-right") == ""
    assert before["hash"] != after["hash"]
    # The removed points are drawn in their own red in the input, and gone from the result.
    assert before["red"] > 0
    assert after["red"] == 0

    page.select_option("#colour-by", "displacement")
    by_displacement = pixels(page)
    assert by_displacement["hash"] != after["hash"]
    expect(page.locator("#legend")).to_contain_text("displacement")
    page.select_option("#view-mode", "side")
    page.select_option("#colour-by", "segment")
    shoot(page, artefacts, "05-side-by-side-segments")

    small = pixels(page)
    page.fill("#point-size", "5")
    assert pixels(page)["lit"] > small["lit"]

    with page.expect_download() as download:
        page.click("#download-result")
    assert Path(download.value.path()).read_bytes() == result

    # Later, in a new page: the job is listed and opens (the cleaned cloud only: the input
    # file stayed with the page it was picked in).
    page.reload()
    page.wait_for_selector("body[data-ready=true]")
    page.click("button[aria-label='Open job bun045.ply']")
    page.wait_for_selector("#viewer[data-state=result]")
    expect(page.locator("#message")).to_contain_text("only the cleaned cloud is shown")
    assert viewer_data(page)["resultDrawn"] == str(counts["kept"])
    assert viewer_data(page)["inputDrawn"] == "0"
    shoot(page, artefacts, "10-reopened-from-recent-jobs")


def test_large_scan_is_thinned_and_says_so(page: Page, server: Server) -> None:
    open_console(page, server, "?max_points=10000")
    pick(page, BUNNY)
    page.wait_for_selector("#viewer[data-state=input]")
    data = viewer_data(page)
    stride = math.ceil(40097 / 10000)
    assert data["inputStride"] == str(stride)
    assert int(data["inputDrawn"]) == math.ceil(40097 / stride)
    assert data["decimated"] == "true"
    expect(page.locator("#viewer-note")).to_contain_text(
        f"showing {math.ceil(40097 / stride):,} of 40,097 points (1 in {stride}"
    )
    thinned = pixels(page)
    page.select_option("#max-points", "100000")  # everything again
    expect(page.locator("#viewer-note")).to_have_text("Input: all 40,097 points shown.")
    assert viewer_data(page)["inputDrawn"] == "40097"
    assert pixels(page)["lit"] > thinned["lit"]


@pytest.mark.parametrize(
    "name", ["golden_ascii.ply", "aliases_ascii.ply", "double_le.ply", "range_grid_be.ply"]
)
def test_preview_reads_every_encoding(page: Page, server: Server, name: str) -> None:
    """three.js's PLYLoader reads ascii, both binary byte orders, every scalar type, extra
    properties and other elements: the page draws every finite point the library reads."""
    path = DATA / name
    points = read_ply(path).points()
    open_console(page, server)
    pick(page, path)
    page.wait_for_selector("#viewer[data-state=input]")
    data = viewer_data(page)
    assert int(data["inputPoints"]) == len(points)
    assert int(data["inputDrawn"]) == int(np.isfinite(points).all(axis=1).sum())


def test_files_can_be_dropped(page: Page, server: Server) -> None:
    open_console(page, server)
    drop = page.evaluate_handle(
        """(text) => {
            const data = new DataTransfer();
            data.items.add(new File([text], "dropped.ply"));
            return data;
        }""",
        SMALL_PLY,
    )
    page.dispatch_event("#drop-zone", "drop", {"dataTransfer": drop})
    page.wait_for_selector("#viewer[data-state=input]")
    expect(page.locator("#scan-info")).to_contain_text("dropped.ply")
    # The picker shows the dropped file too: that is what Submit sends.
    assert page.evaluate("document.getElementById('scan-file').files[0].name") == "dropped.ply"


def test_a_las_scan_is_cleaned_and_shown(page: Page, server: Server, tmp_path: Path) -> None:
    """The page asks for the result as PLY, which it reads and offers: the service answered a
    LAS scan in LAS, and the page said its result was "not a PLY file"."""
    from scanclean.core.formats import write_cloud

    scan = tmp_path / "site.las"
    write_cloud(scan, read_ply(BUNNY), format="las")
    open_console(page, server)
    pick(page, scan)
    page.click("#submit")
    expect(page.locator("#job-status")).to_have_attribute(
        "data-status", "succeeded", timeout=90_000
    )
    page.wait_for_selector("#viewer[data-state=result]")
    job_id = page.get_attribute("#job", "data-job-id")
    with server.client() as client:
        job = client.get(f"/v1/jobs/{job_id}").json()
    assert job["params"]["output"]["format"] == "ply"
    assert int(viewer_data(page)["resultDrawn"]) == job["stats"]["counts"]["kept"]


def test_invalid_parameter_is_shown_next_to_its_field(
    page: Page, server: Server, artefacts: Path
) -> None:
    open_console(page, server)
    pick(page, BUNNY)
    page.click("text=Stage 2: small-scale noise")
    page.fill("#p-small_scale-k", "2")
    # The whole 2 MB scan is uploaded before the params are judged: at 2 MB/s the progress
    # bar has time to show the upload moving.
    cdp = page.context.new_cdp_session(page)
    cdp.send("Network.enable")
    cdp.send(
        "Network.emulateNetworkConditions",
        {"offline": False, "latency": 0, "downloadThroughput": -1, "uploadThroughput": 2e6},
    )
    page.evaluate(
        """() => {
            window.uploadSteps = [];
            new MutationObserver(() => uploadSteps.push(document.getElementById(
                "upload-progress").value)).observe(document.getElementById("upload-progress"),
                {attributes: true});
        }"""
    )
    page.click("#submit")
    with server.client() as client:
        api = client.post(
            "/v1/jobs",
            files={
                "scan": ("b.ply", BUNNY.read_bytes()),
                "params": (None, json.dumps({"small_scale": {"k": 2}}), "application/json"),
            },
        ).json()
    (expected,) = api["errors"]
    assert expected["field"] == "small_scale.k"
    expect(page.locator("#p-small_scale-k-error")).to_have_text(expected["message"])
    steps = page.evaluate("uploadSteps")
    assert any(0 < step < 1 for step in steps), steps
    expect(page.locator("#p-small_scale-k")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#p-small_scale-k")).to_be_focused()
    expect(page.locator("#p-large_scale-radius-error")).to_be_empty()
    expect(page.locator("#scan-error")).to_be_empty()
    shoot(page, artefacts, "06-invalid-parameter")


@pytest.mark.parametrize(
    ("body", "where", "preview"),
    [
        # The header is checked on upload: 422 at once.
        ("ply\nformat foo 1.0\nend_header\n", "line 2", "broken.ply"),
        # The body is read by the worker: the job fails, its error is shown.
        (
            "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
            "property float z\nend_header\n0 0 0\n1 1 x\n",
            "line 9",
            "of the 5 points the header declares",
        ),
    ],
    ids=["bad-header", "bad-body"],
)
def test_malformed_ply_is_shown_next_to_the_file(
    page: Page, server: Server, artefacts: Path, body: str, where: str, preview: str
) -> None:
    open_console(page, server)
    pick(page, ply_file("broken.ply", body))
    expect(page.locator("#scan-info")).to_contain_text(preview)
    page.click("#submit")
    error = page.locator("#scan-error")
    expect(error).to_contain_text(where, timeout=30_000)
    expect(page.locator("#scan-file")).to_have_attribute("aria-invalid", "true")
    shoot(page, artefacts, f"07-malformed-ply-{where.replace(' ', '')}")


def test_keys_and_limits_apply_to_the_console(
    page: Page, guarded_server: Server, artefacts: Path
) -> None:
    """With keys on, the page loads but every API call needs the key (401 shown next to the
    key field); with the key, the upload cap still holds (413 next to the file)."""
    open_console(page, guarded_server)
    pick(page, ply_file("small.ply", SMALL_PLY))
    page.click("#submit")
    expect(page.locator("#api-key-error")).to_have_text(
        "Not authorised: send 'Authorization: Bearer <key>' with a valid API key."
    )
    expect(page.locator("#message")).to_contain_text("API key")
    shoot(page, artefacts, "08-unauthorized")

    page.fill("#api-key", "s3cret-key")
    page.press("#api-key", "Tab")  # commits the field (change event)
    assert page.evaluate("sessionStorage.getItem('scanclean.apiKey')") == "s3cret-key"
    assert "s3cret-key" not in page.evaluate("JSON.stringify(localStorage)")
    pick(page, BUNNY)
    page.click("#submit")
    expect(page.locator("#scan-error")).to_contain_text("Too large")
    expect(page.locator("#api-key-error")).to_be_empty()
    shoot(page, artefacts, "09-too-large")


def test_unknown_job_and_busy_service_messages(page: Page, server: Server) -> None:
    open_console(page, server)
    page.evaluate(
        """localStorage.setItem("scanclean.recentJobs", JSON.stringify([
            {id: "no-such-job", filename: "gone.ply", status: "succeeded",
             created: new Date().toISOString()}]))"""
    )
    page.reload()
    page.wait_for_selector("body[data-ready=true]")
    page.click("button[aria-label='Open job gone.ply']")
    expect(page.locator("#message")).to_contain_text("Not found")
    # A full queue is a race on a real server; the page's handling of the answer is not.
    page.route(
        "**/v1/jobs",
        lambda route: route.fulfill(
            status=503,
            headers={"Retry-After": "7", "Content-Type": "application/problem+json"},
            body=json.dumps({"type": "/problems/overloaded", "title": "Overloaded",
                             "status": 503, "detail": "the job queue is full"}),
        ),
    )  # fmt: skip
    pick(page, BUNNY)
    page.click("#submit")
    expect(page.locator("#message")).to_contain_text("Try again in 7 s")


def test_accessibility_smoke(page: Page, server: Server) -> None:
    """Every control has an accessible name; the upload and the submit button are reachable
    and usable from the keyboard."""
    # Intercept file dialogs from the start (Playwright turns interception on
    # asynchronously; enabling it only around the key press races with the press).
    choosers: list[FileChooser] = []
    page.on("filechooser", choosers.append)
    open_console(page, server)
    unnamed = page.evaluate(
        """() => [...document.querySelectorAll("input, select, button, canvas")]
              .filter((el) => !(el.labels?.length || el.getAttribute("aria-label")
                                || el.textContent.trim()))
              .map((el) => el.id || el.outerHTML)"""
    )
    assert unnamed == []
    order = []
    for _ in range(12):
        page.keyboard.press("Tab")
        order.append(page.evaluate("document.activeElement.id"))
    assert "scan-file" in order
    assert "submit" in order
    assert order.index("scan-file") < order.index("submit")

    page.focus("#submit")
    page.keyboard.press("Enter")  # nothing picked yet: said next to the file control
    expect(page.locator("#scan-error")).to_have_text("Choose a scan first.")
    expect(page.locator("#scan-file")).to_be_focused()
    page.keyboard.press("Space")
    for _ in range(100):
        if choosers:
            break
        page.wait_for_timeout(100)
    assert choosers, "Space on the focused file control opened no file dialog"
    choosers[0].set_files(BUNNY)
    page.wait_for_selector("#viewer[data-state=input]")
    page.focus("#reset-params")
    page.keyboard.press("Shift+Tab")
    assert page.evaluate("document.activeElement.id") == "submit"
