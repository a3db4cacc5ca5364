"""docs/SIM_GUIDE.md's example on a chapter page: registered with the server and mounted as
chapter.js mounts a chapter's placeholder, its widget is built from its manifest alone —
controls, the Kick button, "Run 50 episodes" — and its draw function runs."""
from __future__ import annotations

import socket
import threading
import time

import pytest
from playwright.sync_api import expect

from tests.conftest import MODELS_DIR
from tests.guide_example import js_source, load_sim, unload

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def guide_server(tmp_path_factory):
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    tmp = tmp_path_factory.mktemp("guide")
    _, cls = load_sim(tmp)
    app = create_app(Settings(data_dir=tmp / "data", models_dir=MODELS_DIR, viser=False,
                              train_on_startup=False, start_grader=False,
                              instructor_token="instructor-secret-for-guide-tests"))
    app.state.runtime.sims["hold"] = cls
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{sock.getsockname()[1]}", cls
    server.should_exit = True
    thread.join(timeout=15)
    sock.close()
    unload()


def test_the_guides_sim_appears_on_a_chapter_page(page, guide_server):
    url, cls = guide_server

    page.route("**/static/js/sims/hold.js",
               lambda route: route.fulfill(body=js_source(), content_type="text/javascript"))
    page.goto(f"{url}/chapters/0")
    # what chapter.js does for each placeholder a chapter holds
    page.evaluate("""async () => {
      const el = document.createElement("div");
      el.className = "sim-widget";
      el.dataset.sim = "hold";
      document.getElementById("chapter-body").prepend(el);
      const info = (await (await fetch("/api/sims")).json()).find((s) => s.id === "hold");
      const { mountSim } = await import("/static/js/simwidget.js");
      await mountSim(el, { simId: "hold", info, hasModule: true });
    }""")
    widget = page.locator('.sim-widget[data-sim="hold"]')
    run = widget.locator('button[data-action="run"]')
    expect(run).to_be_enabled(timeout=60_000)
    manifest = cls.manifest()
    expect(widget.locator("button[data-command]")).to_have_text([manifest["commands"]["kick"]["label"]])
    expect(widget.locator('button[data-action="evaluate"]')).to_have_text("Run 50 episodes")
    expect(widget.locator('.segmented label:has(input[value="fit"]) span')).to_have_text("Fitted gain")
    expect(widget.locator('label[for="sim-hold-noise"] span').first).to_have_text("Noise")
    blank = widget.locator("canvas").evaluate("c => c.toDataURL()")
    widget.locator('button[data-command="kick"]').click()
    expect(widget.locator('button[data-command="kick"]')).to_be_enabled()
    widget.locator('button[data-action="step"]').click()
    expect(widget.locator(".sim-detail")).to_contain_text("step 1")
    assert widget.locator("canvas").evaluate("c => c.toDataURL()") != blank   # draw() ran
    widget.locator('button[data-action="evaluate"]').click()
    expect(widget.locator(".sim-eval h4")).to_have_text("Results over 50 episodes")
    methods = widget.locator("table").first    # one row per method, named by the labels
    expect(methods.locator("tbody th")).to_have_text(["Expert", "Fitted gain"], timeout=30_000)
    assert page.console_errors == []
