"""`httm-vggt view` in a real headless browser (Debian's chromium): the page loads with no console message
at all, its own state counts the points the sliders keep, and a screenshot shows the cloud exactly where the
page's camera projects it. Skipped (with the apt line) where chromium is absent."""
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from PIL import Image

from httm_jax import cli
from tests.io.test_export_colmap import synthetic_recon

pytestmark = pytest.mark.slow  # a headless chromium in a subprocess

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
BACKGROUND = (0x15, 0x17, 0x1C)
W, H = 900, 600
PANEL_W = 280                   # the control panel covers x < 280 (top-left); ignored in the pixel checks


def _browser():
    for name in BROWSERS:
        if shutil.which(name):
            return shutil.which(name)
    pytest.skip("no chromium: apt-get install -y chromium (the viewer is checked in a real headless browser)")


def _chromium(tmp_path, url, *mode):
    cmd = [_browser(), "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--enable-logging=stderr", "--v=0", "--hide-scrollbars", f"--window-size={W},{H}",
           "--force-device-scale-factor=1", f"--user-data-dir={tmp_path / 'profile'}",
           "--virtual-time-budget=4000", *mode, url]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    console = [ln for ln in res.stderr.splitlines() if ":CONSOLE" in ln or "Uncaught" in ln]
    assert not console, "console messages:\n" + "\n".join(console)
    return res


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    d = tmp_path_factory.mktemp("view")
    rec = synthetic_recon(s=3, h=28, w=42)
    rec.save(d / "rec", preview=False)
    assert cli.main(["view", str(d / "rec"), "--quiet"]) == 0
    html = (d / "rec" / "viewer.html").read_text()
    payload = json.loads(re.search(r'<script id="data" type="application/json">(.*?)</script>', html, re.S)
                         .group(1).replace("<\\/", "</"))
    assert "http://" not in html and "https://" not in html          # self-contained: nothing to fetch
    return d / "rec" / "viewer.html", payload


def _decode(payload, key, dtype):
    import base64

    return np.frombuffer(base64.b64decode(payload[key]), dtype)


def _project(payload):
    """Pixel coordinates of every point through the page's initial camera (eye behind frame 0's camera)."""
    v = payload["view"]
    pts = _decode(payload, "positions", "<f4").reshape(-1, 3).astype(np.float64)
    fwd = np.asarray(v["forward"]) / np.linalg.norm(v["forward"])
    right = np.cross(fwd, v["up"])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    eye = np.asarray(v["target"]) - v["distance"] * fwd
    rel = pts - eye
    x, y, z = rel @ right, rel @ up, rel @ fwd
    f = 1 / np.tan(0.9 / 2)
    px = (x / z * f / (W / H) + 1) / 2 * W
    py = (1 - y / z * f) / 2 * H
    return px, py, z


def test_viewer_screenshot_shows_the_cloud_where_it_projects(page, tmp_path):
    html, payload = page
    shot = tmp_path / "shot.png"
    _chromium(tmp_path, html.as_uri() + "#conf=0&cams=0", f"--screenshot={shot}")
    img = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert img.shape == (H, W, 3)
    fg = np.abs(img - BACKGROUND).sum(-1) > 12
    fg[:, :PANEL_W] = False
    px, py, z = _project(payload)
    assert np.all(z > 0)
    expected = np.zeros((H, W), bool)
    inside = (px >= 0) & (px < W) & (py >= 0) & (py < H)
    assert inside.mean() > 0.9, "the initial view should frame the cloud"
    expected[py[inside].astype(int), px[inside].astype(int)] = True
    grown = expected.copy()                                   # points are 2 px wide; allow for rasterising
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            grown |= np.roll(np.roll(expected, dy, 0), dx, 1)
    expected[:, :PANEL_W] = grown[:, :PANEL_W] = False
    assert expected.sum() > 2000
    assert fg[expected].mean() > 0.9, "points missing where the cloud projects"
    assert fg[~grown].mean() < 0.002, "pixels drawn where no point projects"
    # colour by image: the drawn pixels carry the frames' colours (blue channel = 60, 120, 180 per frame)
    blues = img[fg & expected][:, 2]
    assert np.isin(blues, [60, 120, 180]).mean() > 0.5


def test_viewer_sliders_filter_by_confidence_and_frames(page, tmp_path):
    html, payload = page
    res = _chromium(tmp_path, html.as_uri() + "#conf=90&frames=1-2&mode=1", "--dump-dom")
    body = re.search(r"<body[^>]*>", res.stdout).group(0)
    drawn = int(re.search(r'data-drawn="(\d+)"', body).group(1))
    assert 'data-errors="0"' in body
    pct = _decode(payload, "conf_pct", "<f4")
    frame = _decode(payload, "frame", "<u2")
    want = int(np.sum((pct >= 90) & (frame >= 1) & (frame <= 2)))
    assert drawn == want and 0 < want < 0.2 * pct.size
    # the percentiles are those of --conf-threshold: 10% of the pixels are at or above the 90th
    assert abs(np.mean(pct >= 90) - 0.10) < 0.01


def test_view_refuses_to_overwrite_and_names_a_bad_folder(page, tmp_path, capsys):
    html, _ = page
    assert cli.main(["view", str(html.parent), "--quiet"]) == 1
    assert "--force" in capsys.readouterr().err
    assert cli.main(["view", str(tmp_path), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert f"no predictions found at {tmp_path}" in err and ".partial" not in err     # the user's path
