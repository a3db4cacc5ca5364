"""Every simulation widget in a real browser (issue #3): it draws, Run animates it, its own
controls work, and its evaluate table renders."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.browser

#: a cold test cache trains the sim's models before `ready`
READY_TIMEOUT_MS = 180_000

#: (chapter, sim, a choice toggle to flip before Run or None, an extra command button or None)
WIDGETS = [
    (0, "road", "dagger", None),
    (2, "bounds", None, "measure"),
    (3, "rock", "multimodal", None),
    (4, "wind", "memoryless", None),
    (5, "gail", None, "train_d"),
    (7, "denoise", "ddim", "sample"),
    (8, "bench", "diffusion", None),
]


def _ready(page, sim: str):
    widget = page.locator(f'.sim-widget[data-sim="{sim}"]')
    page.wait_for_function(
        f"() => {{ const b = document.querySelector('.sim-widget[data-sim={sim}] "
        f"button[data-action=run]'); return b && !b.disabled; }}", timeout=READY_TIMEOUT_MS)
    canvas = widget.locator("canvas").first
    canvas.scroll_into_view_if_needed()
    page.wait_for_timeout(300)
    return widget, canvas


@pytest.mark.parametrize("chapter, sim, toggle, command", WIDGETS, ids=[w[1] for w in WIDGETS])
def test_widget_draws_runs_and_shows_its_evaluate_table(page, live_server, chapter, sim,
                                                        toggle, command):
    page.goto(f"{live_server}/chapters/{chapter}")
    widget, canvas = _ready(page, sim)
    blank = canvas.evaluate("c => { const d = c.getContext('2d').getImageData(0, 0, c.width, "
                            "c.height).data; const s = new Set(); for (let i = 0; i < d.length && "
                            "s.size < 50; i += 16) s.add(d[i] << 16 | d[i+1] << 8 | d[i+2]); "
                            "return s.size; }")
    assert blank > 5, f"{sim}: the canvas looks blank before Run"

    if toggle:  # a choice control: click its label, as a student would
        radio = widget.locator(f'.segmented input[value="{toggle}"]')
        assert not radio.is_checked()
        widget.locator(f'.segmented label:has(input[value="{toggle}"])').click()
        assert radio.is_checked()

    before = canvas.screenshot()
    widget.locator('button[data-action="run"]').click()
    page.wait_for_timeout(1500)
    after = canvas.screenshot()
    assert before != after, f"{sim}: two screenshots of the canvas are identical after Run"
    run = widget.locator('button[data-action="run"]')
    if run.inner_text().strip() == "Pause":
        run.click()

    if command:
        shot = canvas.screenshot()
        widget.locator(f'button[data-command="{command}"]').click()
        page.wait_for_function(
            f"() => {{ const b = document.querySelector('.sim-widget[data-sim={sim}] "
            f"button[data-command={command}]'); return b && !b.disabled; }}", timeout=60_000)
        page.wait_for_timeout(800)
        run = widget.locator('button[data-action="run"]')
        if run.inner_text().strip() == "Pause":
            run.click()
        assert canvas.screenshot() != shot, f"{sim}: the {command} button changed nothing"

    widget.locator('button[data-action="evaluate"]').click()
    table = widget.locator("table").first
    table.wait_for(timeout=120_000)
    rows = table.locator("tbody tr")
    assert rows.count() >= 2, f"{sim}: the evaluate table has fewer than two rows"
    assert widget.locator("table td").first.inner_text().strip()
    assert page.console_errors == []
