"""What a student sees in a real browser: the home page, every chapter page, the road
simulation driven from the page, the quiz, and the page-weight budget (SPEC §10)."""
from __future__ import annotations

from pathlib import Path

import pytest

from server import content
from tests.browser.waiting import wait_until

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parents[2]
PAGE_BUDGET_BYTES = 300 * 1024
#: the road's models may need training on a cold test cache before `ready`
READY_TIMEOUT_MS = 120_000


def _settled(page) -> None:
    """Wait until every widget placeholder on the page has been mounted and every stylesheet
    has arrived (the page is not painted before its head stylesheets, so a student never sees
    the layout a script can measure before them)."""
    wait_until(page,
        "() => [...document.querySelectorAll('.quiz-widget, .sim-widget, .lab-widget')]"
        ".every(el => el.dataset.state) && [...document.querySelectorAll('link[rel=stylesheet]')]"
        ".every(l => l.sheet)")


#: reads the canvas's pixels in the page: the share of teal-ish pixels, the number of distinct
#: colours, and the share of pixels that differ from the previous call's snapshot
CANVAS_PROBE = """(canvas) => {
  const {width, height} = canvas;
  const data = canvas.getContext("2d").getImageData(0, 0, width, height).data;
  const prev = window.__probe;
  let teal = 0, changed = 0;
  const colours = new Set();
  for (let i = 0; i < data.length; i += 4) {
    const r = data[i], g = data[i + 1], b = data[i + 2];
    if (g > r + 30 && b > r + 20) teal++;
    if (colours.size < 5000) colours.add((r << 16) | (g << 8) | b);
    if (prev && (prev[i] !== r || prev[i + 1] !== g || prev[i + 2] !== b)) changed++;
  }
  window.__probe = data;
  const n = width * height;
  return {teal: teal / n, colours: colours.size, changed: prev ? changed / n : null};
}"""


def test_home_page_lists_the_ten_chapters(page, live_server):
    page.goto(live_server + "/")
    titles = page.locator(".chapter-item .ch-title").all_inner_texts()
    assert len(titles) == 10
    for meta, shown in zip(content.chapters(), titles):
        assert meta.title in shown
    assert page.locator("h1").inner_text() == content.lecture().title


@pytest.mark.parametrize("chapter_id", range(10))
def test_every_chapter_page_loads_without_console_errors(page, live_server, chapter_id):
    meta = content.chapter(chapter_id)
    response = page.goto(f"{live_server}/chapters/{chapter_id}")
    assert response.status == 200
    assert page.locator("main h1").inner_text() == meta.title
    _settled(page)
    page.wait_for_timeout(300)
    assert page.console_errors == []


@pytest.mark.parametrize("chapter_id", range(10))
def test_a_chapter_page_transfers_at_most_300_kb(browser, live_server, chapter_id):
    """Cold cache: a new browser context per chapter, every response counted."""
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    pg = context.new_page()
    responses = []
    pg.on("response", responses.append)
    try:
        pg.goto(f"{live_server}/chapters/{chapter_id}", wait_until="networkidle")
        _settled(pg)
        pg.wait_for_load_state("networkidle")
        total = sum(r.request.sizes()["responseBodySize"] + r.request.sizes()["responseHeadersSize"]
                    for r in responses)
    finally:
        context.close()
    assert 0 < total <= PAGE_BUDGET_BYTES, f"{total} bytes over {len(responses)} responses"


def test_unknown_chapter_is_a_friendly_404(page, live_server):
    response = page.goto(f"{live_server}/chapters/42")
    assert response.status == 404
    assert "no chapter 42" in page.locator("h1").inner_text().lower()


def test_pressing_run_shows_the_road_and_a_moving_car(page, live_server):
    if not (ROOT / "static/js/sims/road.js").exists():
        pytest.skip("the road widget (static/js/sims/road.js) is not written yet")
    page.goto(f"{live_server}/chapters/0")
    widget = page.locator('.sim-widget[data-sim="road"]')
    run = widget.locator('button[data-action="run"]')
    run.wait_for()
    wait_until(page,
        "() => { const b = document.querySelector('.sim-widget[data-sim=road] button[data-action=run]');"
        " return b && !b.disabled; }", timeout=READY_TIMEOUT_MS)
    canvas = widget.locator("canvas")
    canvas.scroll_into_view_if_needed()
    page.wait_for_timeout(400)
    before = canvas.evaluate(CANVAS_PROBE)
    assert before["colours"] > 20, "the canvas looks blank before Run"
    # the road: the expert's band is teal (hue between green and blue, green above red)
    assert before["teal"] > 0.001, "no teal expert band on the canvas"

    # DAgger stays on the road, so the episode outlasts the checks below
    widget.locator(".segmented label", has_text="DAgger").click()
    run.click()
    widget.locator('button[data-action="run"]', has_text="Pause").wait_for(timeout=5_000)
    page.wait_for_timeout(1200)
    after = canvas.evaluate(CANVAS_PROBE)
    assert after["changed"] > 0.001, "the canvas did not change while running"
    assert "Running" in widget.locator(".sim-status").inner_text()

    # keyboard on the focused widget: Space pauses, R resets, S steps
    widget.locator(".sim-card").focus()
    page.keyboard.press("Space")
    widget.locator('button[data-action="run"]', has_text="Run").wait_for(timeout=5_000)
    page.keyboard.press("r")
    widget.locator(".sim-status", has_text="Ready").wait_for(timeout=5_000)
    page.keyboard.press("s")
    widget.locator(".sim-status", has_text="Paused").wait_for(timeout=5_000)
    assert page.console_errors == []


def test_answering_the_quiz_shows_the_explanation_and_survives_a_reload(page, live_server):
    quiz = content.quiz("q0")
    wrong = next(i for i in range(len(quiz.choices)) if i != quiz.answer)
    page.goto(f"{live_server}/chapters/0")
    box = page.locator('.quiz-widget[data-quiz="q0"]')
    box.locator(".quiz-choice").nth(wrong).click()
    box.get_by_role("button", name="Check answer").click()
    feedback = box.locator(".quiz-feedback")
    feedback.wait_for()
    assert "Not quite" in feedback.inner_text()
    assert quiz.explanations[wrong] in feedback.inner_text()
    assert "1 attempt" in box.locator(".quiz-attempts").inner_text()

    box.locator(".quiz-choice").nth(quiz.answer).click()
    box.get_by_role("button", name="Check answer").click()
    box.locator(".quiz-feedback.is-correct").wait_for()
    assert quiz.explanations[quiz.answer] in feedback.inner_text()
    assert "2 attempts" in box.locator(".quiz-attempts").inner_text()

    page.reload()
    box.locator(".quiz-feedback.is-correct").wait_for()
    assert quiz.explanations[quiz.answer] in box.locator(".quiz-feedback").inner_text()
    assert box.locator("input[type=radio]").nth(quiz.answer).is_checked()

    page.goto(live_server + "/")
    item = page.locator('.chapter-item[data-chapter="0"]')
    item.locator(".mark", has_text="Quiz").wait_for()
    assert "Read" in item.locator(".marks").inner_text()
    assert page.console_errors == []


def test_chapter_pages_fit_a_phone_screen(browser, live_server):
    """At 390 px no chapter scrolls sideways, and the prose tables become cards that fit
    (a wide formula may scroll inside its own box, never the page)."""
    context = browser.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2)
    pg = context.new_page()
    try:
        for chapter_id in range(10):
            pg.goto(f"{live_server}/chapters/{chapter_id}")
            _settled(pg)
            width = pg.evaluate("document.documentElement.scrollWidth")
            assert width <= 390, f"chapter {chapter_id} scrolls sideways ({width}px)"
            tables = pg.evaluate("""() => [...document.querySelectorAll('.prose .table-wrap')]
                .map(w => [w.scrollWidth, w.clientWidth])""")
            for scroll_w, client_w in tables:
                assert scroll_w <= client_w + 1, f"chapter {chapter_id}: a table needs scrolling"
        pg.goto(live_server + "/")
        assert pg.evaluate("document.documentElement.scrollWidth") <= 390
    finally:
        context.close()


def test_formulas_are_laid_out_as_mathematics(page, live_server):
    """MathML is rendered by the browser itself (no script, no CDN): a fraction's numerator
    sits above its denominator, and every formula has a size."""
    page.goto(f"{live_server}/chapters/7")
    _settled(page)
    boxes = page.evaluate("""() => [...document.querySelectorAll('math')].map(m => {
        const r = m.getBoundingClientRect(); return [r.width, r.height]; })""")
    assert len(boxes) >= 3  # forward process, loss, one DDPM step
    assert all(w > 20 and h > 10 for w, h in boxes), boxes
    num_bottom, den_top = page.evaluate("""() => {
        const f = document.querySelector('math mfrac');
        return [f.children[0].getBoundingClientRect().bottom, f.children[1].getBoundingClientRect().top]; }""")
    assert num_bottom <= den_top + 1, "the fraction is not laid out: is MathML supported?"


@pytest.mark.parametrize("chapter_id", [c.id for c in content.chapters() if c.sims])
def test_every_control_the_prose_names_is_on_the_widget(page, live_server, chapter_id):
    """What a student reads ("press Run 200 episodes") is what the widget shows."""
    from tests.test_content import PENDING_CONTROLS, _norm, named_controls

    sim_id = content.chapter(chapter_id).sims[0]
    page.goto(f"{live_server}/chapters/{chapter_id}")
    wait_until(page,
        f"() => {{ const b = document.querySelector('.sim-widget[data-sim={sim_id}] "
        "button[data-action=run]'); return b && !b.disabled; }", timeout=READY_TIMEOUT_MS)
    texts = page.locator(f'.sim-widget[data-sim="{sim_id}"]').evaluate(
        """w => [...w.querySelectorAll('button, label, .control-label span, .segmented span')]
               .map(e => e.textContent.trim())""")
    shown = {_norm(t) for t in texts}
    missing = [(hook, text) for hook, text in named_controls(content.chapter_html(chapter_id))
               if _norm(text) not in shown and (sim_id, hook) not in PENDING_CONTROLS]
    assert not missing, f"the prose names controls the {sim_id} widget does not show: {missing}"
