// The simulation widget (docs/SIM_GUIDE.md): wires the socket (socket.js), the state and its
// transitions (simstate.js), the DOM (simview.js) and the timing (pacing.js). Everything the
// widget shows about a sim comes from the sim's manifest; a sim module
// (static/js/sims/<id>.js) only draws — `draw(ctx, view)`, and optionally `status(view)`,
// `evaluateTable(data, labels)`, `legend`, `aspect` and `fps`.

import { SimSocket } from "./socket.js";
import { clear } from "./draw.js";
import { h, placeholder } from "./dom.js";
import * as S from "./simstate.js";
import { SimView } from "./simview.js";
import { Painter, Throttle } from "./pacing.js";
import { COMMAND as VIEW3D, mountView3D, offers3D } from "./view3d.js";

export { h, placeholder };

const SET_THROTTLE_MS = 80;      // sliders send `set` at most this often while moving

/**
 * Mount a sim widget into its placeholder. `info` is the sim's manifest from GET /api/sims
 * (null when the backend has no such sim yet); `hasModule` says whether static/js/sims/<id>.js
 * exists (the page knows, so a missing module is never requested).
 */
export async function mountSim(el, { simId, info, hasModule = true }) {
  const soon = (text) => placeholder(el, { kicker: "Live simulation",
                                           title: info?.title || S.humanize(simId), text });
  if (!info || !hasModule) {
    soon(!info ? "This simulation is coming soon: its server side is still being built."
               : "This simulation is coming soon: its drawing is still being built.");
    return null;
  }
  let module;
  try {
    module = (await import(`./sims/${simId}.js`)).default;
    if (!module || typeof module.draw !== "function") throw new Error("no draw()");
  } catch (e) {
    console.warn(`sim ${simId}: widget module unavailable (${e.message})`);
    soon("This simulation is coming soon: its drawing is still being built.");
    return null;
  }
  return new SimWidget(el, info, module);
}

class SimWidget {
  constructor(el, manifest, module) {
    this.el = el;
    this.module = module;
    this.ui = S.initialState(manifest, module);
    this.view = new SimView(el, this.ui, module, {
      run: () => this.act(S.toggleRun),
      step: () => this.act(S.step),
      reset: () => this.act(S.reset),
      evaluate: () => this.act(S.evaluate),
      command: (name) => this.act(S.command, name, {}),
      param: (name, value, now) => this.param(name, value, now),
      key: (e) => this.onKey(e),
    });
    this.mountExtras(manifest);
    this.painter = new Painter(this.view.stage, () => this.paint());
    this.setThrottle = new Throttle(SET_THROTTLE_MS, () => this.act(S.flushSet));
    this.resizeObs = new ResizeObserver(() => this.resize());
    this.resizeObs.observe(this.view.stage);
    this.resize();
    this.socket = new SimSocket(manifest.id, { onState: (s, i) => this.onConn(s, i) });
    this.socket
      .on("ready", (m) => {
        this.socket.clearQueue();
        if (m.manifest) this.mountExtras(m.manifest);
        this.act(S.ready, m);
      })
      .on("frame", (m) => this.act(S.frame, m))
      .on("done", (m) => this.act(S.done, m))
      .on("progress", (m) => this.act(S.progress, m))
      .on("result", (m) => (m.name === VIEW3D && this.view3d ? this.view3d.onResult(m.data)
                                                              : this.act(S.result, m)))
      .on("error", (m) => (this.view3d?.pending && S.COMMAND_ERRORS.includes(m.code)
        ? this.view3d.onError(m.message) : this.act(S.error, m)));
    this.socket.connect();
    this.render();
  }

  /** Server commands with a control of their own (the 3-D view, static/js/view3d.js). */
  mountExtras(manifest) {
    if (this.view3d || !offers3D(manifest)) return;
    this.view.ownControls.add(VIEW3D);
    this.view.build(this.ui);
    this.view3d = mountView3D(this.view.extrasBox, { send: (msg) => this.socket.send(msg) });
  }

  /** Apply a transition, send what it asks for, and repaint. */
  act(transition, ...args) {
    const before = this.ui.phase;
    for (const msg of transition(this.ui, ...args)) {
      if (msg.type === "reset") this.setThrottle.cancel();
      this.socket.send(msg);
    }
    if (transition === S.toggleRun && this.ui.phase === "running" && before !== "running") {
      this.el.dispatchEvent(new CustomEvent("sim-run", { bubbles: true, detail: { sim: this.ui.sim } }));
    }
    if (transition === S.frame) this.view.renderStatus(this.ui, this.detail());
    else this.render();
    this.painter.invalidate();
  }

  param(name, value, now) {
    S.queueSet(this.ui, name, value);
    if (this.ui.everReady) this.setThrottle.poke(now);
  }

  onConn(state, info) {
    S.connection(this.ui, state, info);
    if (state === S.Conn.CLOSED && info.final && !this.ui.everReady) {
      this.destroy();
      placeholder(this.el, { kicker: "Live simulation", title: this.ui.title,
                             text: "This simulation is not available on this server yet." });
      return;
    }
    this.render();
  }

  onKey(e) {
    if (e.altKey || e.ctrlKey || e.metaKey) return;
    const t = e.target;
    const tag = t.tagName;
    if (tag === "TEXTAREA" || (tag === "INPUT" && !["range", "radio", "checkbox"].includes(t.type))) return;
    const key = e.key.toLowerCase();
    if (key === " " || e.code === "Space") {
      if (tag === "BUTTON" || (tag === "INPUT" && t.type !== "range")) return; // native activation
      e.preventDefault();
      this.act(S.toggleRun);
    } else if (key === "r") {
      e.preventDefault();
      this.act(S.reset);
    } else if (key === "s") {
      e.preventDefault();
      this.act(S.step);
    }
  }

  detail() {
    const { ui } = this;
    if (!ui.everReady || !ui.state) return "";
    let extra = "";
    if (typeof this.module.status === "function") {
      try { extra = this.module.status(this.drawView()) || ""; }
      catch (e) { console.error(`sim ${ui.sim}: status() failed`, e); }
    }
    return extra || (ui.step ? `step ${ui.step}` : "");
  }

  render() {
    this.view.render(this.ui);
    this.view.renderStatus(this.ui, this.detail());
  }

  drawView() { return S.view(this.ui, this.view.width, this.view.height); }

  resize() {
    if (this.view.size()) this.painter.invalidate();
  }

  paint() {
    const { ctx, dpr } = this.view;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    const view = this.drawView();
    clear(ctx, view);
    if (!this.ui.everReady || !this.ui.scene) return;
    ctx.save();
    try {
      this.module.draw(ctx, view);
    } catch (e) {
      if (!this.drawFailed) console.error(`sim ${this.ui.sim}: draw() failed`, e);
      this.drawFailed = true;
    }
    ctx.restore();
  }

  destroy() {
    this.socket.close();
    this.resizeObs?.disconnect();
    this.painter.stop();
    this.setThrottle.cancel();
  }
}
