"""The widget draws the same picture from delta frames (``?frames=delta``: only what changed,
trails a point at a time) as from whole frames: in a real browser, two sockets play the same
seeded episode, one in each encoding, through the widget's own state code (simstate.js) and
the sim's own drawing module; the two canvases must match pixel for pixel."""
from __future__ import annotations

import pytest

import sims

pytestmark = pytest.mark.browser

#: steps played per sim (a gail step is a whole adversarial round)
STEPS = {"gail": 3}

PLAY = """async ([sim, steps]) => {
  const S = await import("/static/js/simstate.js");
  const mod = (await import(`/static/js/sims/${sim}.js`)).default;
  async function play(frames) {
    const ws = new WebSocket(`ws://${location.host}/ws/sims/${sim}?frames=${frames}`);
    const inbox = [];
    let wake = null;
    ws.onmessage = (ev) => { inbox.push(JSON.parse(ev.data)); if (wake) wake(); };
    const next = async (type) => {
      for (;;) {
        while (inbox.length) { const m = inbox.shift(); if (m.type === type) return m; }
        await new Promise((r) => { wake = r; });
      }
    };
    const ready = await next("ready");
    const ui = S.initialState(ready.manifest, mod);
    S.ready(ui, ready);
    let bytes = 0;
    const take = async () => { const m = await next("frame"); bytes += JSON.stringify(m).length; S.frame(ui, m); };
    ws.send(JSON.stringify({ type: "reset", seed: 11 }));
    await take();
    for (let i = 0; i < steps; i++) { ws.send(JSON.stringify({ type: "step" })); await take(); }
    ws.close();
    ui.phase = "idle";
    const canvas = document.createElement("canvas");
    const width = 640, height = Math.round(640 / (mod.aspect || 16 / 9));
    canvas.width = width; canvas.height = height;
    const ctx = canvas.getContext("2d");
    mod.draw(ctx, S.view(ui, width, height));
    return { pixels: canvas.toDataURL(), state: ui.state, frames: ui.frames.length, bytes };
  }
  return { full: await play("full"), delta: await play("delta") };
}"""


@pytest.mark.parametrize("sim", list(sims.SIMS))
def test_delta_frames_draw_the_same_picture_as_full_frames(page, live_server, sim):
    page.goto(f"{live_server}/")
    out = page.evaluate(PLAY, [sim, STEPS.get(sim, 40)])
    full, delta = out["full"], out["delta"]
    assert delta["state"] == full["state"]
    assert delta["frames"] == full["frames"] > 1
    assert delta["pixels"] == full["pixels"]
    assert len(set(full["pixels"])) > 20          # something was drawn
    assert delta["bytes"] < full["bytes"]
    assert not page.console_errors
