"""The preview: a self-contained meshcat page, opened in a real headless Chromium
(Debian's package), whose screenshot must show the robot and the holder."""

from __future__ import annotations

import io
import re
import shutil
import time

import numpy as np
import pytest

from command import main
from robot.preview import HOLDER_COLOR, prism_mesh


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("no Chromium: install Debian's package (apt-get install chromium); .ci/run does")


# As the machine's probe starts it: without the background-networking flags Chromium keeps
# dialling hosts this closed network refuses.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 "--disable-dev-shm-usage", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-quic"]
RENDER_DEADLINE = 90.0  # [s] a slow machine's software WebGL takes seconds for the first frame
HOLDER_PIXELS, ROBOT_PIXELS = 800, 3000  # fewer than these in a 1200 x 900 screenshot: not shown


def _scene_pixels(png: bytes) -> tuple[int, int]:
    """(holder, robot) pixel counts of a screenshot: lit orange faces of the holder's hue, and the
    light grey of the Panda's links."""
    import matplotlib.image as mpimg

    img = (mpimg.imread(io.BytesIO(png))[..., :3] * 255).astype(int)
    holder = (img[..., 0] > 150) & (img[..., 2] < 90) & (img[..., 1] > 40) & (img[..., 1] < img[..., 0] - 40)
    robot = (np.abs(img - img.mean(axis=-1, keepdims=True)).max(axis=-1) < 12) & (img.mean(axis=-1) > 170)
    return int(holder.sum()), int(robot.sum())


def test_prism_mesh_is_closed(task):
    v, f = prism_mesh(task.supports[0].polygon.vertices, 0.02)
    edges = {}
    for tri in f:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edges[(a, b)] = edges.get((a, b), 0) + 1
    # Closed and consistently oriented: every edge is used once in each direction.
    assert all(edges.get((b, a)) == 1 for (a, b) in edges)
    # Its volume (divergence theorem) is the polygon's area times the thickness.
    vol = sum(np.dot(v[a], np.cross(v[b], v[c])) for a, b, c in f) / 6.0
    x, y = task.supports[0].polygon.vertices.T
    area = 0.5 * abs(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    assert abs(vol) == pytest.approx(area * 0.02, rel=1e-9)


@pytest.fixture(scope="module")
def page(default_trajectory_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("preview") / "preview.html"
    assert main(["preview", str(default_trajectory_file), "--html", str(out)]) == 0
    return out


def test_preview_page_is_self_contained(page):
    html = page.read_text()
    assert len(html) > 100_000  # the robot's meshes are inside
    assert not re.search(r'(src|href)\s*=\s*["\']https?://', html), "the page would need the network"


def test_browser_screenshot_shows_robot_and_holder(page, tmp_path):
    from playwright.sync_api import sync_playwright

    r, g, b = (HOLDER_COLOR >> 16) & 255, (HOLDER_COLOR >> 8) & 255, HOLDER_COLOR & 255
    assert (r, g, b) == (0xE0, 0x70, 0x20)  # the hue _scene_pixels looks for
    # The page builds its scene in script after the load event and software WebGL draws the
    # first frame seconds later on a slow machine, so screenshots are taken until the scene
    # is there or the deadline passes: a page that never shows it fails.
    seen = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=_chromium(), headless=True, args=CHROMIUM_ARGS)
        try:
            tab = browser.new_page(viewport={"width": 1200, "height": 900})
            tab.goto(page.as_uri(), wait_until="load", timeout=RENDER_DEADLINE * 1000)
            deadline = time.monotonic() + RENDER_DEADLINE
            while True:
                png = tab.screenshot(timeout=RENDER_DEADLINE * 1000)
                seen.append(_scene_pixels(png))
                if (seen[-1][0] > HOLDER_PIXELS and seen[-1][1] > ROBOT_PIXELS) or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
        finally:
            browser.close()
    (tmp_path / "shot.png").write_bytes(png)
    holder, robot = seen[-1]
    assert holder > HOLDER_PIXELS, f"holder pixels {holder} after {len(seen)} screenshots: {seen[-5:]}"
    assert robot > ROBOT_PIXELS, f"robot (light grey) pixels {robot} after {len(seen)} screenshots: {seen[-5:]}"
