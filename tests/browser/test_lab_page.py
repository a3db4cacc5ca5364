"""The lab widget in a real browser (headless Chromium via Playwright): open chapter 3,
submit the starter, then the reference, and see the result panel, the rows and the plot.

Screenshots go to ``screenshots/`` (git-ignored) for a human to look at.
"""
from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import pytest

from tests.browser.waiting import wait_until

playwright = pytest.importorskip("playwright.sync_api")

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
SHOTS = ROOT / "screenshots"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    if not os.path.exists(CHROMIUM):
        pytest.skip("no Chromium at /usr/bin/chromium")
    data = tmp_path_factory.mktemp("lab-page")
    app = create_app(Settings(data_dir=data, train_on_startup=False, start_grader=True,
                              viser=False, instructor_token="instructor-secret-for-tests"))
    port = _free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.time() + 60
    while not srv.started and time.time() < deadline:
        time.sleep(0.05)
    if not app.state.grader or not app.state.grader.status()["available"]:
        srv.should_exit = True
        pytest.skip("sandbox unavailable here")
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(10)


@pytest.fixture(scope="module")
def browser():
    with playwright.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        yield b
        b.close()


def _submit_and_wait(page, widget, n_before: int):
    widget.locator('[data-action="submit"]').click()
    wait_until(page,
        "([sel, n]) => document.querySelectorAll(sel).length > n && "
        "!document.querySelector('.lab-widget [data-action=submit]').disabled",
        arg=[".lab-widget .lab-history-item", n_before], timeout=20000)


def _unstick_topbar(page):
    # the sticky top bar would otherwise cover part of an element screenshot
    page.add_style_tag(content=".topbar { position: static !important; }")


def _canvas_has_ink(page) -> bool:
    return page.evaluate("""() => {
        const c = document.querySelector('.lab-widget canvas.lab-plot');
        if (!c || !c.width) return false;
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const colours = new Set();
        for (let i = 0; i < d.length; i += 4 * 97) colours.add(d[i] + ',' + d[i + 1] + ',' + d[i + 2]);
        return colours.size > 4;
    }""")


def test_chapter_3_lab_grades_starter_then_reference(server, browser):
    SHOTS.mkdir(exist_ok=True)
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server}/chapters/3")
    _unstick_topbar(page)
    widget = page.locator('.lab-widget[data-lab="mean-vs-mode"]')
    widget.locator("textarea.lab-code").wait_for(timeout=15000)
    starter = (ROOT / "labs" / "mean-vs-mode" / "starter.py").read_text()
    assert widget.locator("textarea.lab-code").input_value() == starter
    assert widget.locator(".lab-gutter").inner_text().startswith("1\n2\n3")

    _submit_and_wait(page, widget, 0)
    score = widget.locator(".lab-score-value").inner_text()
    assert score.endswith("/ 10") and not score.startswith("10")
    assert widget.locator(".lab-test").count() == 5
    assert widget.locator(".lab-test-fail").count() >= 1
    widget.screenshot(path=str(SHOTS / "lab-mean-vs-mode-starter.png"))

    # the editor: Tab inserts four spaces, Shift+Tab takes them away
    ta = widget.locator("textarea.lab-code")
    ta.fill("x")
    ta.press("Home")
    ta.press("Tab")
    assert ta.input_value() == "    x"
    ta.press("Shift+Tab")
    assert ta.input_value() == "x"

    reference = (ROOT / "labs" / "mean-vs-mode" / "reference.py").read_text()
    ta.fill(reference)
    ta.press("Control+Enter")                     # the keyboard shortcut submits
    wait_until(page,
        "() => document.querySelectorAll('.lab-widget .lab-history-item').length >= 2 && "
        "!document.querySelector('.lab-widget [data-action=submit]').disabled", timeout=20000)
    assert widget.locator(".lab-score-value").inner_text() == "10 / 10"
    assert widget.locator(".lab-test-pass").count() == 5
    assert _canvas_has_ink(page)
    widget.screenshot(path=str(SHOTS / "lab-mean-vs-mode-reference.png"))

    # the draft survives a reload; history entries open old results
    page.reload()
    widget.locator("textarea.lab-code").wait_for()
    wait_until(page, "() => document.querySelectorAll('.lab-widget .lab-history-item').length >= 2")
    assert widget.locator("textarea.lab-code").input_value() == reference
    widget.locator(".lab-history summary").click()
    widget.locator(".lab-history-item").last.click()
    page.wait_for_selector(".lab-widget .lab-score-value")
    assert not widget.locator(".lab-score-value").inner_text().startswith("10 ")
    assert widget.locator('[data-action="load"]').count() == 1
    assert errors == []
    page.close()


@pytest.mark.parametrize("chapter,lab_id", [(2, "dagger-aggregate"), (6, "gail-reward")])
def test_other_labs_draw_their_outcome(server, browser, chapter, lab_id):
    page = browser.new_page(viewport={"width": 1100, "height": 900})
    page.goto(f"{server}/chapters/{chapter}")
    _unstick_topbar(page)
    widget = page.locator(f'.lab-widget[data-lab="{lab_id}"]')
    widget.locator("textarea.lab-code").wait_for(timeout=15000)
    widget.locator(".lab-instructions summary").click()
    body = widget.locator(".lab-instructions-body")
    assert body.locator("pre code").count() >= 1 and body.locator("h4").count() >= 2
    assert "<" not in body.locator("p").first.inner_text()
    if lab_id == "dagger-aggregate":
        assert body.locator("table td").count() >= 12
        body.screenshot(path=str(SHOTS / "lab-instructions.png"))
    widget.locator(".lab-instructions summary").click()
    widget.locator("textarea.lab-code").fill((ROOT / "labs" / lab_id / "reference.py").read_text())
    _submit_and_wait(page, widget, 0)
    assert widget.locator(".lab-score-value").inner_text() == "10 / 10"
    assert _canvas_has_ink(page)
    widget.screenshot(path=str(SHOTS / f"lab-{lab_id}-reference.png"))
    page.set_viewport_size({"width": 390, "height": 800})      # phone width: plots restack
    page.wait_for_timeout(300)
    assert _canvas_has_ink(page)
    widget.locator(".lab-result").screenshot(path=str(SHOTS / f"lab-{lab_id}-phone.png"))
    page.close()
