"""The preview (issue 7): a self-contained meshcat page, opened in a real headless Chromium
(Debian's package), whose screenshot must show the robot and the holder."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import numpy as np
import pytest

from pbd.cli import main
from robot.preview import HOLDER_COLOR, prism_mesh


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail("no Chromium: install Debian's package (apt-get install chromium); .ci/run does")


def _kill_matching(text: str) -> None:
    """Kill every process whose command line mentions `text` (Linux /proc)."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if text in (entry / "cmdline").read_bytes().decode(errors="replace"):
                os.kill(int(entry.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            pass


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
    shot = tmp_path / "shot.png"
    # A profile of its own: a Chromium left running elsewhere holds the default profile's lock,
    # and a new one would hand the page over to it and wait.
    cmd = [_chromium(), "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
           "--use-angle=swiftshader", "--no-first-run", "--no-default-browser-check", "--disable-dev-shm-usage",
           f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,900", "--timeout=8000",
           f"--screenshot={shot}", page.as_uri()]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        assert proc.wait(timeout=120) == 0
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        _kill_matching(str(tmp_path / "profile"))  # helpers (zygote, crash handler) leave the group
    assert shot.exists()
    import matplotlib.image as mpimg

    img = (mpimg.imread(shot)[..., :3] * 255).astype(int)
    r, g, b = (HOLDER_COLOR >> 16) & 255, (HOLDER_COLOR >> 8) & 255, HOLDER_COLOR & 255
    # Lit orange faces: red high, blue low, green between (hue of the holder's colour).
    holder = (img[..., 0] > 150) & (img[..., 2] < 90) & (img[..., 1] > 40) & (img[..., 1] < img[..., 0] - 40)
    robot = (np.abs(img - img.mean(axis=-1, keepdims=True)).max(axis=-1) < 12) & (img.mean(axis=-1) > 170)
    assert (r, g, b) == (0xE0, 0x70, 0x20)
    assert holder.sum() > 800, f"holder pixels {holder.sum()}"
    assert robot.sum() > 3000, f"robot (light grey) pixels {robot.sum()}"
