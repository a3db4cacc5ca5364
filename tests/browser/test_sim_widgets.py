"""Every simulation widget in a real browser: it draws, Run animates it, its own controls work,
its evaluate table renders, and what it shows is exactly what the sim's manifest declares.
The widget's state transitions (static/js/simstate.js) are checked in the same browser, with
no server involved."""
from __future__ import annotations

import json

import pytest
from playwright.sync_api import expect

import sims
from tests.browser.waiting import wait_until

pytestmark = pytest.mark.browser

#: a cold test cache trains the sim's models before `ready`
READY_TIMEOUT_MS = 180_000

#: (chapter, sim, a choice toggle to flip before Run or None)
WIDGETS = [
    (0, "road", "dagger"),
    (2, "bounds", None),
    (3, "rock", "multimodal"),
    (4, "wind", "memoryless"),
    (5, "gail", None),
    (7, "denoise", "ddim"),
    (8, "bench", "diffusion"),
]

#: a cheap fingerprint of the canvas pixels
FINGERPRINT = ("c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; "
               "let h = 0; for (let i = 0; i < d.length; i += 28) h = (h * 31 + d[i]) | 0; return h; }")
DISTINCT = ("c => { const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; "
            "const s = new Set(); for (let i = 0; i < d.length && s.size < 50; i += 16) "
            "s.add(d[i] << 16 | d[i+1] << 8 | d[i+2]); return s.size; }")


def _ready(page, sim: str):
    widget = page.locator(f'.sim-widget[data-sim="{sim}"]')
    expect(widget.locator('button[data-action="run"]')).to_be_enabled(timeout=READY_TIMEOUT_MS)
    canvas = widget.locator("canvas").first
    canvas.scroll_into_view_if_needed()
    wait_until(page, f"() => ({DISTINCT})(document.querySelector("
               f"'.sim-widget[data-sim={sim}] canvas')) > 5")
    return widget, canvas


def _served(page, live_server: str, sim: str) -> dict:
    """The manifest the server publishes (the sim's own, plus any server commands)."""
    return {m["id"]: m for m in page.request.get(f"{live_server}/api/sims").json()}[sim]


def _changes(page, sim: str, before: int, timeout: int = 20_000) -> None:
    """Wait until the canvas differs from the fingerprint ``before``."""
    wait_until(page,
        f"([before]) => ({FINGERPRINT})(document.querySelector('.sim-widget[data-sim={sim}] "
        f"canvas')) !== before", arg=[before], timeout=timeout)


def _pause(widget) -> None:
    run = widget.locator('button[data-action="run"]')
    if run.inner_text().strip() == "Pause":
        run.click()
    expect(run).to_have_text("Run")


@pytest.mark.parametrize("chapter, sim, toggle", WIDGETS, ids=[w[1] for w in WIDGETS])
def test_widget_draws_runs_and_shows_its_evaluate_table(page, live_server, chapter, sim, toggle):
    page.goto(f"{live_server}/chapters/{chapter}")
    widget, canvas = _ready(page, sim)
    manifest = _served(page, live_server, sim)

    if toggle:  # a choice control: click its label, as a student would
        radio = widget.locator(f'.segmented input[value="{toggle}"]')
        expect(radio).not_to_be_checked()
        widget.locator(f'.segmented label:has(input[value="{toggle}"])').click()
        expect(radio).to_be_checked()

    before = canvas.evaluate(FINGERPRINT)
    widget.locator('button[data-action="run"]').click()
    _changes(page, sim, before)
    _pause(widget)

    for name, spec in manifest["commands"].items():
        if name == "evaluate" or spec.get("server"):   # server commands open other views
            continue
        shot = canvas.evaluate(FINGERPRINT)
        button = widget.locator(f'button[data-command="{name}"]')
        button.click()
        expect(button).to_be_enabled(timeout=60_000)    # the result came back
        if spec["returns_state"]:    # a state command leaves the episode paused, or plays it
            expect(widget.locator('button[data-action="run"]')).to_have_text(
                "Pause" if spec.get("then_run") else "Run")
        _changes(page, sim, shot, timeout=60_000)
        _pause(widget)

    widget.locator('button[data-action="evaluate"]').click()
    table = widget.locator("table").first
    table.wait_for(timeout=120_000)
    assert table.locator("tbody tr").count() >= 2, f"{sim}: the evaluate table has fewer than two rows"
    expect(widget.locator("table td").first).not_to_be_empty()
    expect(widget.locator(".sim-eval h4")).to_have_text(manifest["evaluate"]["heading"])
    # every cell names its column, so a phone can show a row as a card of "column: value"
    unlabelled = widget.locator("table.eval-table").evaluate_all(
        """ts => ts.flatMap(t => { const cols = [...t.tHead.rows[0].cells].map(c => c.textContent);
             return [...t.tBodies[0].rows].flatMap(r => [...r.cells].filter((c, i) =>
               cols[i] && c.dataset.label !== cols[i]).map(c => c.textContent)); })""")
    assert unlabelled == [], f"{sim}: cells without their column's name: {unlabelled[:5]}"
    assert page.console_errors == []


def test_denoise_sample_plays_the_batch_step_by_step(page, live_server):
    page.goto(f"{live_server}/chapters/7")
    widget, canvas = _ready(page, "denoise")
    detail = widget.locator(".sim-detail")
    widget.locator('button[data-command="sample"]').click()
    expect(widget.locator('button[data-action="run"]')).to_have_text("Pause", timeout=30_000)
    wait_until(page, "() => /step [1-9]\\d*\\/\\d+/.test(document.querySelector("
               "'.sim-widget[data-sim=denoise] .sim-detail').textContent)", timeout=30_000)
    first = detail.inner_text()
    page.wait_for_timeout(400)
    assert detail.inner_text() != first, "the batch does not move after Sample"
    _pause(widget)
    assert page.console_errors == []


@pytest.mark.parametrize("chapter, sim", [(w[0], w[1]) for w in WIDGETS], ids=[w[1] for w in WIDGETS])
def test_the_widget_renders_exactly_its_manifest(page, live_server, chapter, sim):
    """Labels, command buttons, evaluate's label and the choices' names: one source."""
    page.goto(f"{live_server}/chapters/{chapter}")
    widget, _ = _ready(page, sim)
    manifest = _served(page, live_server, sim)
    assert {k: v for k, v in manifest.items() if k != "commands"} == {
        k: v for k, v in sims.load(sim).manifest().items() if k != "commands"}
    buttons = widget.locator("button[data-command]")
    # the 3-D view (a server command) has a control of its own (static/js/view3d.js)
    own = {"view3d"} & set(manifest["commands"])
    expect(widget.locator(".view3d-open")).to_have_count(len(own))
    expected = [(n, c["label"]) for n, c in manifest["commands"].items()
                if n != "evaluate" and n not in own]
    assert [(b.get_attribute("data-command"), b.inner_text().strip())
            for b in buttons.all()] == expected
    expect(widget.locator('button[data-action="evaluate"]')).to_have_text(
        manifest["evaluate"]["label"])
    for name, p in manifest["params"].items():
        control = widget.locator(".control", has=page.locator(f'[id="sim-{sim}-{name}"], '
                                                              f'input[name="sim-{sim}-{name}"]'))
        expect(control.locator(".control-label span").first).to_have_text(p.get("label") or name)
        for choice in p.get("choices") or ():
            text = widget.locator(f'.segmented label:has(input[value="{choice}"]) span')
            expect(text).to_have_text(manifest["labels"].get(choice, choice.capitalize()))


def test_gail_run_button_reads_run_after_train_d_interrupts_a_run(page, live_server):
    page.goto(f"{live_server}/chapters/5")
    widget, _ = _ready(page, "gail")
    run = widget.locator('button[data-action="run"]')
    run.click()
    expect(run).to_have_text("Pause")
    widget.locator('button[data-command="train_d"]').click()
    expect(run).to_have_text("Run")
    expect(widget.locator('button[data-command="train_d"]')).to_be_enabled(timeout=60_000)
    expect(run).to_have_text("Run")


TRANSITIONS = """async () => {
  const S = await import('/static/js/simstate.js');
  const manifest = %s;
  const ui = S.initialState(manifest, {fps: 5});
  const out = {};
  out.beforeReady = S.toggleRun(ui);
  S.progress(ui, {type: 'progress', task: 'fit', done: 1, total: 3, kind: 'training'});
  out.training = ui.phase;
  S.queueSet(ui, 'drift', 0.5);            // moved while the models trained
  out.ready = S.ready(ui, {type: 'ready', params: {drift: 0, horizon: 20, mode: 'a'},
                           scene: {}, manifest});
  out.run = S.toggleRun(ui);
  out.phaseRunning = ui.phase;
  out.stateCommand = S.command(ui, 'bump');
  out.phaseAfterBump = ui.phase;
  out.busy = S.command(ui, 'rewind');
  S.result(ui, {type: 'result', name: 'bump', data: {}});
  out.pendingAfter = ui.pending;
  S.done(ui, {type: 'done', summary: {}});
  out.stepAfterDone = S.step(ui);
  S.error(ui, {type: 'error', code: 'episode_over', message: 'x'});
  out.phaseAfterOver = ui.phase;
  out.evaluate = S.evaluate(ui);
  S.progress(ui, {type: 'progress', task: 'evaluate', done: 2, total: 4, kind: 'command',
                  command: 'evaluate'});
  out.evalProgress = ui.evalProgress;
  S.queueSet(ui, 'drift', 0.5);
  out.unchanged = S.flushSet(ui);
  S.queueSet(ui, 'drift', -0.25);
  out.changed = S.flushSet(ui);
  out.labelled = S.humanize('a', manifest.labels);
  return out;
}"""


def test_state_transitions_in_the_browser(page, live_server):
    """simstate.js is pure: fed messages and clicks, it returns the messages to send."""
    from tests.helpers import CounterSim
    manifest = {**CounterSim.manifest(), "labels": {"a": "Mode A"}}
    page.goto(f"{live_server}/")
    out = page.evaluate(TRANSITIONS % json.dumps(manifest))
    assert out["beforeReady"] == [] and out["training"] == "training"
    assert out["ready"] == [{"type": "reset", "params": {"drift": 0.5, "horizon": 20, "mode": "a"}}]
    assert out["run"] == [{"type": "run", "fps": 5}] and out["phaseRunning"] == "running"
    assert out["stateCommand"] == [{"type": "command", "name": "bump", "args": {}}]
    assert out["phaseAfterBump"] == "idle"       # bump returns a state: the run was paused
    assert out["busy"] == [] and out["pendingAfter"] is None
    assert out["stepAfterDone"] == [{"type": "reset", "params": {"drift": 0.5, "horizon": 20,
                                                                 "mode": "a"}}, {"type": "step"}]
    assert out["phaseAfterOver"] == "done"
    assert out["evaluate"] == [{"type": "command", "name": "evaluate",
                                "args": {"drift": 0.5, "horizon": 20, "mode": "a", "episodes": 100}}]
    assert out["evalProgress"] == {"done": 2, "total": 4}
    assert out["unchanged"] == [] and out["changed"] == [{"type": "set", "params": {"drift": -0.25}}]
    assert out["labelled"] == "Mode A"
    assert page.console_errors == []
