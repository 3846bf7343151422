"""How the console's viewer copes with a 1M-point scan: prints a table.

    PYTHONPATH=. python tests/console/bench_viewer.py [points]

Starts a real ``scanclean serve``, writes a noisy sphere of ``points`` (default 1,000,000)
as binary and as ascii PLY, and for each "Draw at most" setting measures, in headless
Chromium: the time from picking the file to the first frame (read + parse + thin + upload to
the GPU), and the frames drawn during 3 s of orbit dragging. Chromium renders with
SwiftShader (software WebGL on the CPU) here, so the frame rates are a floor, far below a
station with a GPU; compare rows with each other, not with a real screen.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _browser import CHROMIUM, CHROMIUM_ARGS, serve
from playwright.sync_api import sync_playwright

CAPS = (100_000, 300_000, 1_000_000)


def sphere_ply(n: int, folder: Path) -> dict[str, Path]:
    rng = np.random.default_rng(0)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = (v + rng.normal(scale=0.003, size=v.shape)).astype("<f4")
    header = (
        "ply\nformat {} 1.0\nelement vertex " + str(n) + "\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    binary = folder / "sphere_bin.ply"
    binary.write_bytes(header.format("binary_little_endian").encode() + v.tobytes())
    ascii_ = folder / "sphere_ascii.ply"
    with ascii_.open("wb") as out:
        out.write(header.format("ascii").encode())
        np.savetxt(out, v, fmt="%.6f")
    return {"binary": binary, "ascii": ascii_}


def main(n: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        files = sphere_ply(n, Path(tmp))
        server_run = serve(Path(tmp))
        server = next(server_run)
        print(f"{n:,} points; SwiftShader (CPU) WebGL, 1400 x 1000 window\n")
        print("| PLY | draw at most | drawn | pick to first frame (s) | frames in 3 s of orbit |")
        print("|---|---|---|---|---|")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
            for kind, path in files.items():
                for cap in CAPS:
                    page = browser.new_page(viewport={"width": 1400, "height": 1000})
                    page.goto(f"{server.url}/?max_points={cap}")
                    page.wait_for_selector("body[data-ready=true]")
                    start = time.perf_counter()
                    page.set_input_files("#scan-file", path)
                    page.wait_for_selector("#viewer[data-state=input]", timeout=300_000)
                    page.wait_for_function("+document.getElementById('viewer').dataset.frames > 0")
                    loaded = time.perf_counter() - start
                    first = int(page.get_attribute("#viewer", "data-frames") or 0)
                    box = page.locator("#canvas").bounding_box()
                    assert box is not None
                    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
                    page.mouse.move(x, y)
                    page.mouse.down()
                    start, step = time.perf_counter(), 0
                    while time.perf_counter() - start < 3:
                        step += 1
                        page.mouse.move(x + 10 * (step % 40), y)
                    page.mouse.up()
                    frames = int(page.get_attribute("#viewer", "data-frames") or 0) - first
                    drawn = int(page.get_attribute("#viewer", "data-input-drawn") or 0)
                    print(f"| {kind} | {cap:,} | {drawn:,} | {loaded:.2f} | {frames} |")
                    page.close()
            browser.close()
        server_run.close()


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000)
