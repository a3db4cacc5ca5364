"""The instructor dashboard in headless Chromium, with a seeded class of 36 students at mixed
progress (one of them named like an HTML tag), at 1280 px and at phone width; and every page
of the app under the Content-Security-Policy without a console error.

Screenshots go to ``screenshots/`` (git-ignored) for a human to look at.
"""
from __future__ import annotations

import random
import re
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import expect

from server import content
from tests.browser.conftest import _unavailable  # noqa: F401  (the browser fixture uses it)
from tests.conftest import MODELS_DIR
from tests.labs.conftest import FakeGrader, source

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
SHOTS = ROOT / "screenshots"
TOKEN = "instructor-secret-for-browser-tests"
EVIL = "<img src=x onerror=alert(1)>"
STUDENTS = 36
LABS = {"mean-vs-mode": source("mean-vs-mode", "reference.py"),
        "dagger-aggregate": source("dagger-aggregate", "reference.py"),
        "gail-reward": source("gail-reward", "reference.py")}
STARTERS = {lab: source(lab, "starter.py") for lab in LABS}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def seed(base: str) -> list[dict]:
    """36 students: some read everything, some only the start; quiz answers and lab
    submissions drawn with a fixed seed."""
    rng = random.Random(7)
    quizzes = content.quizzes()
    people = []
    with httpx.Client(base_url=base, timeout=30) as c:
        for i in range(STUDENTS):
            name = EVIL if i == 3 else f"Student {i:02d} " + rng.choice(["Ada", "Grace", "Alan", "Zoë", "Linus"])
            s = c.post("/api/students", json={"name": name}).json()
            h = {"Authorization": f"Bearer {s['token']}"}
            reach = rng.randint(0, 10)
            for ch in range(reach):
                c.get(f"/api/chapters/{ch}", headers=h)
            for q in quizzes:
                if q.chapter < reach:
                    pick = q.answer if rng.random() < 0.6 else rng.randrange(len(q.choices))
                    c.post(f"/api/quizzes/{q.id}/answers", json={"choice": pick}, headers=h)
            for lab, chapter in (("dagger-aggregate", 2), ("mean-vs-mode", 3), ("gail-reward", 6)):
                if chapter < reach:
                    code = LABS[lab] if rng.random() < 0.5 else STARTERS[lab]
                    r = c.post(f"/api/labs/{lab}/submissions", json={"code": code}, headers=h)
                    assert r.status_code == 201, r.text
            people.append({**s, "reach": reach})
    return people


@pytest.fixture(scope="module")
def class_server(tmp_path_factory):
    import uvicorn

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("class-page"), models_dir=MODELS_DIR,
                              viser=False, train_on_startup=False, start_grader=False,
                              instructor_token=TOKEN))
    port = _free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not srv.started:
        assert thread.is_alive() and time.monotonic() < deadline, "the server did not start"
        time.sleep(0.05)
    app.state.grader = FakeGrader()
    base = f"http://127.0.0.1:{port}"
    people = seed(base)
    app.state.live_sessions.update({
        "a": {"sim": "road", "student": people[0]["id"], "since": time.time() - 40, "running": True},
        "b": {"sim": "bench", "student": people[3]["id"], "since": time.time() - 5, "running": False}})
    yield {"base": base, "app": app, "people": people}
    srv.should_exit = True
    thread.join(10)


def open_dashboard(browser, base, width, height):
    context = browser.new_context(viewport={"width": width, "height": height})
    page = context.new_page()
    page.console_errors = []
    page.on("console", lambda m: page.console_errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: page.console_errors.append(f"uncaught: {e}"))
    page.set_default_timeout(20_000)
    page.goto(f"{base}/instructor")
    page.fill("#ins-token", TOKEN)
    page.click("#ins-token-form button")
    page.wait_for_selector("#matrix tbody tr")
    return context, page


@pytest.mark.parametrize("width,height", [(1280, 900), (390, 844)], ids=["desktop", "phone"])
def test_dashboard_shows_the_class(browser, class_server, width, height):
    base, people = class_server["base"], class_server["people"]
    context, page = open_dashboard(browser, base, width, height)
    try:
        assert page.locator("#matrix tbody tr").count() == STUDENTS
        # every chapter a student reached is marked opened (or better) in their row
        row = page.locator("#matrix tbody tr").nth(0)
        reached = people[0]["reach"]
        marked = row.locator("td .cell:not([class='cell'])").count()
        assert marked == reached
        # the student named like a tag is text everywhere, never an element
        assert page.locator("#matrix .who .name", has_text=EVIL).count() == 1
        assert page.locator("img[src='x']").count() == 0
        page.wait_for_selector(".quiz-item")
        assert page.locator(".quiz-item").count() == 8
        assert page.locator(".quiz-item .bars li.key").count() == 8       # the key marked once each
        assert page.locator(".lab-card").count() == 3
        # live panel: two students connected
        expect(page.locator("#live-summary")).to_have_text(re.compile(r"^2 students"))
        assert page.locator("#live-students li", has_text=EVIL).count() == 1
        SHOTS.mkdir(exist_ok=True)
        name = "desktop" if width > 600 else "phone"
        page.evaluate("window.scrollTo(0, 0)")
        page.screenshot(path=str(SHOTS / f"instructor-{name}.png"))
        # submissions: code shown as text, per-test feedback
        page.locator(".sub-item").first.click()
        page.wait_for_selector("#subs-detail pre.code")
        assert "def " in page.locator("#subs-detail pre.code").inner_text()
        assert page.locator("#subs-detail .tests li").count() >= 3
        # no sideways scrolling of the page itself (the matrix scrolls inside its box)
        overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
        assert overflow <= 1, f"the page is {overflow}px wider than the screen"
        page.locator("#quizzes").scroll_into_view_if_needed()
        page.screenshot(path=str(SHOTS / f"instructor-{name}-quizzes.png"))
        page.locator("#submissions").scroll_into_view_if_needed()
        page.screenshot(path=str(SHOTS / f"instructor-{name}-submissions.png"))
        # the token is kept for the tab: a reload opens the dashboard again without asking
        page.reload()
        page.wait_for_selector("#matrix tbody tr")
        assert page.locator("#ins-signin").is_hidden()
        assert page.console_errors == []
    finally:
        context.close()


def test_live_panel_updates_by_itself_and_regrade_reports(browser, class_server):
    app, people = class_server["app"], class_server["people"]
    context, page = open_dashboard(browser, class_server["base"], 1280, 900)
    try:
        # (no wait_for_function: Playwright evaluates its predicate with eval, which the CSP refuses)
        expect(page.locator("#live-summary")).to_have_text(re.compile(r"^2 students"))
        app.state.live_sessions["c"] = {"sim": "gail", "student": people[5]["id"],
                                        "since": time.time(), "running": True}
        expect(page.locator("#live-summary")).to_have_text(re.compile(r"^3 students"), timeout=10_000)
        app.state.live_sessions.pop("c")
        card = page.locator(".lab-card[data-lab='mean-vs-mode']")
        card.locator("button").click()
        card.locator(".regrade-note", has_text="Done").wait_for()
        assert re.fullmatch(r"Done: \d+ regraded · \d+ scores? changed \(\d+ up, \d+ down\)",
                            card.locator(".regrade-note").inner_text())
        assert page.console_errors == []
    finally:
        context.close()


def test_a_wrong_token_is_refused_and_asked_again(browser, class_server):
    context = browser.new_context()
    page = context.new_page()
    try:
        page.goto(f"{class_server['base']}/instructor")
        page.fill("#ins-token", "not-the-token")
        page.click("#ins-token-form button")
        page.wait_for_selector("#ins-signin-error:has-text('instructor token')")
        assert page.locator("#ins-app").is_hidden()
    finally:
        context.close()


PAGES = ["/", *(f"/chapters/{c.id}" for c in content.chapters()), "/instructor", "/docs", "/redoc"]


def test_every_page_satisfies_the_csp(browser, class_server):
    """Lecture, lab and instructor pages (and the API docs) load under the policy with no
    console error at all — a violation is reported as one."""
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(f"{page.url}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"{page.url}: uncaught {e}"))
    try:
        for path in PAGES:
            page.goto(f"{class_server['base']}{path}")
            page.wait_for_load_state("networkidle")
            csp = page.evaluate("fetch(location.href).then(r => r.headers.get('content-security-policy'))")
            assert "script-src 'self'" in csp and "unsafe-inline" not in csp.split("script-src")[1].split(";")[0]
        assert [e for e in errors if "Content Security Policy" in e or "Refused" in e] == []
        assert errors == []
    finally:
        context.close()


def test_a_personal_link_signs_in_and_names_stay_text_on_student_pages(browser, class_server):
    base = class_server["base"]
    roster = f'"{EVIL} Jr.",evil.jr@example.org\n'
    r = httpx.post(f"{base}/api/instructor/roster", content=roster.encode(),
                   headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "text/csv"})
    assert r.status_code == 201, r.text
    student = r.json()["students"][0]
    context = browser.new_context(viewport={"width": 390, "height": 844})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"uncaught: {e}"))
    try:
        page.goto(student["join_link"])                     # /?join=<personal code>
        page.fill("#welcome-name", "Someone")
        page.click("#welcome button[type=submit]")
        expect(page.locator("#identity .identity-name")).to_have_text(f"{EVIL} Jr.")
        me = page.evaluate("fetch('/api/me', {headers: {Authorization: 'Bearer ' + "
                           "localStorage.getItem('lecture.token')}}).then(r => r.json())")
        assert me["id"] == student["id"] and me["email"] == "evil.jr@example.org"
        for path in ("/chapters/3", "/chapters/6"):          # lab pages
            page.goto(f"{base}{path}")
            expect(page.locator("#identity .identity-name")).to_have_text(f"{EVIL} Jr.")
            page.wait_for_load_state("networkidle")
        assert page.locator("img[src='x']").count() == 0
        assert errors == []
    finally:
        context.close()


def test_a_personal_link_claims_its_student_in_a_browser_that_already_has_one(browser, class_server):
    """A browser holding another student's token, opened on a personal link, becomes the roster
    student — even when the student skips the welcome form and goes straight to a chapter."""
    base = class_server["base"]
    r = httpx.post(f"{base}/api/instructor/roster", content=b"Ada Lovelace,ada@example.org\n",
                   headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "text/csv"})
    assert r.status_code == 201, r.text
    student = r.json()["students"][0]
    context = browser.new_context()
    page = context.new_page()
    try:
        page.goto(f"{base}/")
        page.evaluate("localStorage.setItem('lecture.token', 'someone-elses-stale-token')")
        page.goto(student["join_link"])
        page.goto(f"{base}/chapters/1")                      # no name saved on the home page
        expect(page.locator("#identity .identity-name")).to_have_text("Ada Lovelace")
        me = page.evaluate("fetch('/api/me', {headers: {Authorization: 'Bearer ' + "
                           "localStorage.getItem('lecture.token')}}).then(r => r.json())")
        assert me["id"] == student["id"]
        page.goto(student["join_link"])                      # the same link again: no new sign-in
        token = page.evaluate("localStorage.getItem('lecture.token')")
        page.goto(f"{base}/chapters/2")
        expect(page.locator("#identity .identity-name")).to_have_text("Ada Lovelace")
        assert page.evaluate("localStorage.getItem('lecture.token')") == token
    finally:
        context.close()
