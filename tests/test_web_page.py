"""The web page end to end in headless Chromium: upload, click, read the grasps the page shows."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")
playwright_api = pytest.importorskip("playwright.sync_api")

from PIL import Image  # noqa: E402

from graspsam.apps.server import create_app  # noqa: E402
from graspsam.inference.predictor import GraspPredictor  # noqa: E402
from inference_standin import LiveServer, StandInGraspSAM  # noqa: E402

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (apt-get install -y chromium)"
    ),
]
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
]


def test_click_shows_mask_and_grasps(tmp_path: Path) -> None:
    img = np.random.default_rng(0).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    path = tmp_path / "scene.png"
    Image.fromarray(img).save(path)
    app = create_app({"standin": lambda: GraspPredictor(StandInGraspSAM())})
    with LiveServer(app) as server, playwright_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            external: list[str] = []
            page.on(
                "request",
                lambda r: (
                    external.append(r.url) if not r.url.startswith((server.url, "blob:", "data:")) else None
                ),
            )
            page.goto(server.url)
            page.wait_for_function("document.querySelectorAll('#model option').length > 0")
            page.set_input_files("#file", str(path))
            page.wait_for_function(
                "document.getElementById('status').textContent.startsWith('ready')", timeout=30_000
            )
            before = page.evaluate(
                "Array.from(document.getElementById('canvas').getContext('2d')"
                ".getImageData(0, 0, 160, 120).data)"
            )
            # Click at image pixel (100, 60): the canvas may be scaled by CSS, so go through its box.
            box = page.locator("#canvas").bounding_box()
            x, y = 100, 60
            page.mouse.click(
                box["x"] + (x + 0.5) * box["width"] / 160, box["y"] + (y + 0.5) * box["height"] / 120
            )
            page.wait_for_function(
                "document.getElementById('status').textContent.startsWith('done')", timeout=30_000
            )
            rows = page.locator("#grasps tbody tr.grasp")
            assert rows.count() >= 1
            cells = rows.nth(0).locator("td").all_inner_texts()
            gx, gy = float(cells[2]), float(cells[3])
            assert abs(gx - x) <= 8 and abs(gy - y) <= 8  # the stand-in grasps where one clicks
            after = page.evaluate(
                "Array.from(document.getElementById('canvas').getContext('2d')"
                ".getImageData(0, 0, 160, 120).data)"
            )
            changed = (np.array(before) != np.array(after)).reshape(120, 160, 4).any(axis=2)
            assert changed[y, x] and changed.sum() > 100  # mask + rectangle drawn around the click
            assert not errors, errors
            assert not external, external  # offline: nothing fetched from outside
            # A bad prompt shows the server's message instead of breaking the page.
            page.check("input[value=bg]")
            page.click("#reset")
            page.mouse.click(box["x"] + 10, box["y"] + 10)
            page.wait_for_function("document.getElementById('status').textContent.includes('foreground')")
        finally:
            browser.close()
