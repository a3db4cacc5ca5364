"""The 3-D scenes in headless Chromium with software WebGL: each scene renders through the
app's proxy, framed, in the lecture's colours, with its labels. Screenshots are kept under
``.cache/screens/`` (or $LECTURE_SCREENS) for a person to look at."""
from __future__ import annotations

import asyncio
import os
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.browser.conftest import launch_chromium
from tests.viser.conftest import SimClient

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
SCREENS = Path(os.environ.get("LECTURE_SCREENS", ROOT / ".cache" / "screens"))
WEBGL_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
              "--disable-background-networking", "--no-first-run"]
# SPEC §6, as server/viser3d/scenes.py draws them
TEAL, WARM, RED = (14, 138, 134), (226, 121, 47), (210, 66, 79)


@pytest.fixture(scope="module")
def chromium():
    yield from launch_chromium(WEBGL_ARGS)


@pytest.fixture
def loop():
    """An event loop on its own thread (Playwright's sync API owns this one)."""
    lp = asyncio.new_event_loop()
    thread = threading.Thread(target=lp.run_forever, daemon=True)
    thread.start()
    yield lambda coro: asyncio.run_coroutine_threadsafe(coro, lp).result(240)
    lp.call_soon_threadsafe(lp.stop)
    thread.join(5)


def share_of(img: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> float:
    """The share of pixels within ``tol`` (per channel) of a colour, allowing for shading."""
    d = np.abs(img[..., :3].astype(int) - np.array(rgb)).max(axis=-1)
    return float((d <= tol).mean())


def labels_share(scene: np.ndarray, surface: tuple[int, int, int]) -> float:
    """The share of white pixels (Viser's label boxes) over the lane or track, found by its
    colour; without labels that region has none (the white sky lies outside it)."""
    where = np.abs(scene.astype(int) - np.array(surface)).max(-1) < 30
    rows, cols = np.flatnonzero(where.any(1)), np.flatnonzero(where.any(0))
    box = scene[max(rows[0] - 40, 0):rows[-1] + 40, cols[0]:cols[-1]]
    return float((box.min(-1) >= 250).mean())


def shoot(chromium, live, url: str, name: str, settled=lambda img: True) -> np.ndarray:
    from PIL import Image

    context = chromium.new_context(viewport={"width": 1280, "height": 720})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"uncaught: {e}"))
    page.goto(f"{live.base}{url}")
    page.wait_for_selector("canvas", timeout=30_000)
    page.wait_for_timeout(6000)              # software WebGL: a few frames a second
    for button in page.locator(".mantine-Notification-root button").all():
        button.click()                       # the "software rendering" notice covers the scene
    page.wait_for_timeout(1500)
    SCREENS.mkdir(parents=True, exist_ok=True)
    path = SCREENS / f"viser-{name}.png"
    for _ in range(4):                       # a loaded machine may need a few more frames
        page.screenshot(path=str(path), timeout=60_000)
        img = np.asarray(Image.open(path).convert("RGB"))
        if settled(img[:, :900]):
            break
        page.wait_for_timeout(4000)
    context.close()
    csp = [e for e in errors if "Content Security Policy" in e]
    assert not csp, csp
    return img


def test_the_bench_scene_renders_lane_rock_band_car_and_plan(live, chromium, loop):
    async def prepare():
        b = await SimClient.open(live, "bench", live.student("Ada"))
        await b.send(type="reset", params={"method": "diffusion", "noise": 0.08}, seed=3)
        await b.expect("frame")
        state = (await b.steps(130))["state"]
        url = (await b.view3d())["data"]["url"]
        return b, state, url
    b, state, url = loop(prepare())
    try:
        assert state["plan"] and not state["failure"]
        img = shoot(chromium, live, url, "bench",
                    lambda im: labels_share(im, (190, 186, 176)) > 0.005)
        scene = img[:, :900]                 # the 3-D view, left of Viser's panel
        assert share_of(scene, TEAL) > 0.004, "the expert band is missing"
        assert share_of(scene, RED) > 0.001, "the rock is missing"
        assert share_of(scene, WARM) > 0.0005, "the car, its trail and plan are missing"
        # framed: the lane spans most of the view's width
        lane = np.abs(scene.astype(int) - np.array([190, 186, 176])).max(-1) < 30
        cols = np.flatnonzero(lane.any(axis=0))
        assert cols.size and cols[-1] - cols[0] > 0.6 * scene.shape[1]
        assert labels_share(scene, (190, 186, 176)) > 0.005, "the labels are missing"
    finally:
        loop(b.close())


def test_the_wind_scene_renders_robot_teacher_and_both_winds(live, chromium, loop):
    async def prepare():
        w = await SimClient.open(live, "wind", live.student("Grace"))
        await w.send(type="reset", params={"wind": 0.8}, seed=2)
        await w.expect("frame")
        state = (await w.steps(120))["state"]
        url = (await w.view3d())["data"]["url"]
        return w, state, url
    w, _, url = loop(prepare())
    try:
        img = shoot(chromium, live, url, "wind",
                    lambda im: labels_share(im, (222, 219, 210)) > 0.003)
        scene = img[:, :900]
        assert share_of(scene, TEAL) > 0.0005, "the teacher, its track or the true wind is missing"
        assert share_of(scene, WARM) > 0.0008, "the robot, its track or its estimate is missing"
        field = share_of(scene, (132, 146, 168))
        assert field > 0.002, "the wind field is missing"
        assert labels_share(scene, (222, 219, 210)) > 0.003, "the labels are missing"
    finally:
        loop(w.close())


CONTROL_PAGE = """
async (simId) => {
  const { mountView3D, offers3D } = await import("/static/js/view3d.js");
  const host = document.createElement("div");
  host.id = "v3d-host";
  document.body.prepend(host);
  const ws = new WebSocket(`ws://${location.host}/ws/sims/${simId}`);
  await new Promise((ok) => ws.addEventListener("message", function once(ev) {
    const m = JSON.parse(ev.data);
    if (m.type !== "ready") return;
    ws.removeEventListener("message", once);
    window.__offers = offers3D(m.manifest);
    const v = mountView3D(host, { send: (msg) => ws.send(JSON.stringify(msg)) });
    ws.addEventListener("message", (e) => {
      const x = JSON.parse(e.data);
      if (x.type === "result" && x.name === "view3d") v.onResult(x.data);
      if (x.type === "error") v.onError(x.message);
    });
    ok();
  }));
}
"""


def test_the_view_in_3d_control_opens_the_scene_in_the_page(live, chromium):
    context = chromium.new_context(viewport={"width": 1100, "height": 900})
    page = context.new_page()
    page.goto(f"{live.base}/")
    page.evaluate(CONTROL_PAGE, "bench")
    assert page.evaluate("window.__offers") is True
    page.click("#v3d-host .view3d-open")
    frame_el = page.wait_for_selector("#v3d-host iframe.view3d-iframe", timeout=20_000)
    assert frame_el.get_attribute("src").startswith("/viser/")
    frame = frame_el.content_frame()
    frame.wait_for_selector("canvas", timeout=30_000)
    assert "follows this simulation" in page.inner_text("#v3d-host .view3d-note")
    context.close()


def test_without_viser_the_control_says_why(tmp_path, chromium):
    from tests.viser.conftest import make_app, serve
    live, stop = serve(make_app(tmp_path, viser=False))
    try:
        context = chromium.new_context()
        page = context.new_page()
        page.goto(f"{live.base}/")
        page.evaluate(CONTROL_PAGE, "bench")
        # a selector, not wait_for_function: Playwright polls a predicate with eval, which the
        # page's CSP refuses whenever the first check does not already hold
        page.wait_for_selector("#v3d-host .view3d[data-state='absent']", timeout=20_000)
        assert page.is_disabled("#v3d-host .view3d-open")
        assert "--no-viser" in page.inner_text("#v3d-host .view3d-note")
        context.close()
    finally:
        stop()
