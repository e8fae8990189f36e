"""`opengaff view demo` in a real browser: headless Chromium (Debian's package, `./setup.sh` installs it when run as
root) driven by Playwright. The screenshots' image region is compared with the library's renders of the same
camera: first the scene, then the "white plate" heatmap; an absent word must show "no match"."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# flags for a closed network: no background services, no QUIC, no GPU (Playwright adds a fresh --user-data-dir)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = (1000, 600)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two images' pixels (all channels): tolerant of JPEG and resampling."""
    a, b = a.astype(np.float64).ravel(), b.astype(np.float64).ravel()
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b) + 1e-12))


def _region(img: np.ndarray) -> np.ndarray:
    """The part of the canvas no panel covers: left of the control panel, below the top-left notices, above
    the axes gizmo (fractions of the viewport)."""
    H, W = img.shape[:2]
    return img[int(0.28 * H):int(0.88 * H), :int(0.64 * W)]


def _shot(page, path: Path, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    page.screenshot(path=str(path))
    return np.asarray(Image.open(path).convert("RGB").resize(size, Image.BILINEAR))  # [h, w, 3]


def _wait_text(page, pred, what: str, timeout: float = 60.0) -> str:
    t0 = time.time()
    while time.time() - t0 < timeout:
        body = page.inner_text("body")
        if pred(body):
            return body
        time.sleep(0.25)
    raise AssertionError(f"page never showed {what}; it shows: {page.inner_text('body')[:600]!r}")


def _frame_no(body: str) -> int:
    import re

    m = re.search(r"frame #(\d+)", body)
    return int(m.group(1)) if m else 0


@pytest.fixture(scope="module")
def browser():
    pw = pytest.importorskip("playwright.sync_api", reason="playwright is not installed (./setup.sh installs it)")
    pytest.importorskip("viser", reason="viser is not installed (./setup.sh installs it)")
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no Chromium at {CHROMIUM} (./setup.sh installs Debian's when run as root with apt-get)")
    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def server():
    if not (ROOT / "data" / "artifacts" / "demo" / "stage2.zarr" / "zarr.json").is_file():
        pytest.skip("the demo scene is not trained here (run `dvc repro` first)")
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), OPENGAFF_PLAIN_PROGRESS="1")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "view", "demo", "--port", str(port)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = []
    t0 = time.time()
    while time.time() - t0 < 120:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        out.append(line)
        if "opengaff view demo: http://localhost:" in line:
            break
    else:
        proc.kill()
    if proc.poll() is not None:
        pytest.fail(f"`opengaff view demo` exited {proc.returncode}: {''.join(out)[-2000:]}")
    yield f"http://127.0.0.1:{port}"
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def library():
    """The library's own renders of the viewer's start camera at the size the page renders (CPU)."""
    from pipeline.core.context import make_context
    from pipeline.preprocess.embedding import EmbedConfig
    from pipeline.query.answer import QueryConfig
    from pipeline.query.viewer import camera_to_view, load_scene, render_size, view_to_camera
    from stages import view as mod

    ctx = make_context(mod.NAME, mod.NAMESPACES, "demo", None, ROOT / "params.yaml", ROOT)
    sc = load_scene(ctx.paths, ctx.get("query", QueryConfig), ctx.get("embed", EmbedConfig), ctx.base.seed, "cpu")
    cam = view_to_camera(sc.start, sc.start_K, *sc.size)
    W, H = render_size(*VIEWPORT, sc.core.max_side)
    w2c, K = camera_to_view(cam, W, H)
    core = sc.core
    rgb = core.frame("RGB", w2c, K, W, H)
    core.query.update(text="white plate")
    heat = core.frame("Relevancy heatmap", w2c, K, W, H)
    return rgb, heat, (W, H)


def test_view_shows_the_scene_then_the_heatmap_and_no_match(browser, server, library, tmp_path):
    rgb, heat, size = library
    page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
    page.goto(server)
    body = _wait_text(page, lambda b: _frame_no(b) >= 1, "a rendered frame")
    assert "CPU: rendering at reduced resolution" in body
    time.sleep(1.0)  # the frame is on the canvas once the next animation frame ran
    shot = _shot(page, tmp_path / "scene.png", size)
    c_rgb = _corr(_region(shot), _region(rgb))
    assert c_rgb > 0.9, f"the page does not show the demo scene from its first eval view (corr {c_rgb:.3f})"

    n = _frame_no(page.inner_text("body"))
    box = page.locator("label:text-is('Query')").locator("xpath=following::input[1]")
    box.fill("white plate")
    box.press("Enter")
    _wait_text(page, lambda b: "Gaussians selected" in b and _frame_no(b) > n, "the white plate's selection")
    time.sleep(1.0)
    shot = _shot(page, tmp_path / "heatmap.png", size)
    c_heat, c_plain = _corr(_region(shot), _region(heat)), _corr(_region(shot), _region(rgb))
    assert c_heat > 0.9 and c_heat > c_plain + 0.05, (c_heat, c_plain)

    box.fill("giraffe")
    box.press("Enter")
    _wait_text(page, lambda b: "no match" in b, '"no match" for an absent word')
    page.close()
