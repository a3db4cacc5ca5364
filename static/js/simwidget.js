// The simulation widget framework (docs/SIM_GUIDE.md). It owns everything around a sim's
// canvas: the socket (through socket.js), the controls built from the `ready` schema,
// Run / Pause / Step / Reset and their keys, the status line, the evaluate table and the
// progress bars. A sim module (static/js/sims/<id>.js) only draws and declares extras.
//
// Each widget keeps its UI state in one table (`ui`, see initialState); socket messages and
// clicks update it, `render` writes it into the DOM, and the canvas is repainted from it on
// requestAnimationFrame when something changed.

import { SimSocket, ConnState } from "./socket.js";
import { clear, color } from "./draw.js";
import { evaluateTables, tableElement, humanize } from "./evaltable.js";
import { h, placeholder } from "./dom.js";
import { buildControls } from "./controls.js";

export { h, placeholder };

const MAX_FRAMES = 400;          // recent states kept for trails (view.frames)
const SET_THROTTLE_MS = 80;      // sliders send `set` at most this often while moving
const DEFAULT_FPS = 30;

// What "Run 100 episodes" sends per sim where SPEC §6 names another count; a module may
// override with `evaluate: {label, args}`.
const EVALUATE_DEFAULTS = {
  gail: { label: "Run 30 rounds", args: { rounds: 30 } },
  denoise: { label: "Draw 1000 samples", args: { samples: 1000 } },
};
const EVALUATE_FALLBACK = { label: "Run 100 episodes", args: { episodes: 100 } };

/** The widget's whole UI state: one table, updated by messages and clicks. */
function initialState(info, module) {
  const schema = info.params || {};
  const params = Object.fromEntries(Object.entries(schema).map(([k, p]) => [k, p.default]));
  return {
    sim: info.id,
    title: info.title || humanize(info.id),
    conn: ConnState.CONNECTING,
    phase: "loading",        // loading | training | idle | running | done
    everReady: false,
    schema,
    params,
    commands: info.commands || ["evaluate"],
    scene: null,
    state: null,
    frames: [],
    step: 0,
    results: {},
    progress: null,          // the last progress message (any task)
    training: null,          // the last training progress before `ready`
    summary: null,
    pending: null,           // name of a command awaiting its result
    evalProgress: null,
    evalData: null,
    evalArgs: null,
    message: "",
    messageKind: "info",     // info | error
    fps: module.fps || DEFAULT_FPS,
  };
}

// ---- entry points ----------------------------------------------------------------------------

/**
 * Mount a sim widget into its placeholder. `info` is the sim's entry from GET /api/sims
 * (null when the backend has no such sim yet); `hasModule` says whether static/js/sims/<id>.js
 * exists (the page knows, so a missing module is never requested).
 */
export async function mountSim(el, { simId, info, hasModule = true }) {
  if (!info || !hasModule) {
    placeholder(el, {
      kicker: "Live simulation",
      title: info?.title || humanize(simId),
      text: !info
        ? "This simulation is coming soon: its server side is still being built."
        : "This simulation is coming soon: its drawing is still being built.",
    });
    return null;
  }
  let module;
  try {
    module = (await import(`./sims/${simId}.js`)).default;
    if (!module || typeof module.draw !== "function") throw new Error("no draw()");
  } catch (e) {
    console.warn(`sim ${simId}: widget module unavailable (${e.message})`);
    placeholder(el, { kicker: "Live simulation", title: info.title,
                      text: "This simulation is coming soon: its drawing is still being built." });
    return null;
  }
  return new SimWidget(el, info, module);
}

// ---- the widget --------------------------------------------------------------------------------

class SimWidget {
  constructor(el, info, module) {
    this.el = el;
    this.module = module;
    this.ui = initialState(info, module);
    this.evaluate = module.evaluate || EVALUATE_DEFAULTS[info.id] || EVALUATE_FALLBACK;
    this.dirty = true;
    this.visible = true;
    this.rafId = 0;
    this.pendingSet = {};
    this.lastSent = {};      // param values the running episode already has
    this.setTimer = null;
    this.lastSetAt = 0;
    this.build();
    this.socket = new SimSocket(info.id, { onState: (s, i) => this.onConn(s, i) });
    this.socket
      .on("ready", (m) => this.onReady(m))
      .on("frame", (m) => this.onFrame(m))
      .on("done", (m) => this.onDone(m))
      .on("progress", (m) => this.onProgress(m))
      .on("result", (m) => this.onResult(m))
      .on("error", (m) => this.onError(m));
    this.socket.connect();
    this.render();
  }

  // ---- DOM -----------------------------------------------------------------------------
  build() {
    const { ui, module } = this;
    this.el.replaceChildren();
    this.el.dataset.state = "live";
    const keysId = `sim-keys-${ui.sim}`;
    this.connEl = h("span", { class: "conn", "data-state": ui.conn }, "connecting");
    this.canvas = h("canvas", { role: "img", "aria-label": `${ui.title}: live simulation canvas` });
    this.ctx = this.canvas.getContext("2d");
    this.overlay = h("div", { class: "sim-overlay" });
    this.stage = h("div", { class: "sim-stage" }, [this.canvas, this.overlay]);
    this.controls = h("div", { class: "sim-controls" });
    this.runBtn = h("button", { type: "button", class: "primary", "data-action": "run" }, "Run");
    this.stepBtn = h("button", { type: "button", "data-action": "step" }, "Step");
    this.resetBtn = h("button", { type: "button", "data-action": "reset" }, "Reset");
    this.extraBtns = (module.buttons || []).map((b) =>
      h("button", { type: "button", "data-command": b.command }, b.label));
    this.evalBtn = h("button", { type: "button", "data-action": "evaluate" }, this.evaluate.label);
    // the phase and messages are announced; the per-frame detail (step counts) is not
    this.statusEl = h("span", { role: "status", "aria-live": "polite" });
    this.detailEl = h("span", { class: "sim-detail" });
    this.statusLine = h("p", { class: "sim-status" }, [this.statusEl, this.detailEl]);
    this.evalBox = h("div", { class: "sim-eval", hidden: "" });
    const legend = (module.legend || []).length
      ? h("ul", { class: "sim-legend", "aria-label": "Legend" }, module.legend.map((item) =>
          h("li", {}, [h("span", { class: "swatch", style: `background:${color(item.color)}` }), item.label])))
      : null;
    this.card = h("div", {
      class: "widget-card sim-card", tabindex: "0", role: "group",
      "aria-label": `Simulation: ${ui.title}`, "aria-describedby": keysId,
    }, [
      h("div", { class: "widget-head" }, [
        h("div", {}, [h("span", { class: "widget-kicker" }, "Live simulation"),
                      h("h3", { class: "widget-title" }, ui.title)]),
        this.connEl,
      ]),
      this.stage,
      legend,
      this.controls,
      h("div", { class: "sim-actions" }, [
        this.runBtn, this.stepBtn, this.resetBtn, ...this.extraBtns,
        h("span", { class: "spacer" }), this.evalBtn,
      ]),
      this.statusLine,
      h("p", { class: "sim-keys", id: keysId }, [
        "Keys when focused: ", h("kbd", {}, "Space"), " run / pause · ",
        h("kbd", {}, "S"), " step · ", h("kbd", {}, "R"), " reset",
      ]),
      this.evalBox,
    ]);
    this.el.appendChild(this.card);
    this.buildControls();

    this.runBtn.addEventListener("click", () => this.toggleRun());
    this.stepBtn.addEventListener("click", () => this.doStep());
    this.resetBtn.addEventListener("click", () => this.doReset());
    this.evalBtn.addEventListener("click", () => this.doEvaluate());
    this.extraBtns.forEach((btn, i) => btn.addEventListener("click", () => {
      const b = module.buttons[i];
      this.doCommand(b.command, b.args || {});
    }));
    this.card.addEventListener("keydown", (e) => this.onKey(e));

    this.resizeObs = new ResizeObserver(() => this.resize());
    this.resizeObs.observe(this.stage);
    this.visObs = new IntersectionObserver((entries) => {
      this.visible = entries.some((e) => e.isIntersecting);
      if (this.visible) { clearTimeout(this.idleTimer); this.idleTimer = 0; this.schedule(); }
    });
    this.visObs.observe(this.stage);
    this.resize();
  }

  /** Controls from the schema (controls.js); a change updates `ui.params` and is sent. */
  buildControls() {
    const { ui } = this;
    this.syncControls = buildControls(this.controls, ui.sim, ui.schema, ui.params, (name, value, now) => {
      ui.params[name] = value;
      this.queueSet(name, value, now);
    });
  }

  // ---- user actions ------------------------------------------------------------------------
  say(message, kind = "info") { this.ui.message = message; this.ui.messageKind = kind; }

  toggleRun() {
    const { ui } = this;
    if (!ui.everReady) return;
    this.say("");
    if (ui.phase === "running") {
      this.socket.pause();
      ui.phase = "idle";
    } else {
      if (ui.phase === "done") this.startEpisode();
      this.flushSet();
      this.socket.run(ui.fps);
      ui.phase = "running";
      this.el.dispatchEvent(new CustomEvent("sim-run", { bubbles: true, detail: { sim: ui.sim } }));
    }
    this.render();
  }

  doStep() {
    const { ui } = this;
    if (!ui.everReady) return;
    this.say("");
    if (ui.phase === "done") this.startEpisode();
    this.flushSet();
    this.socket.step();
    ui.phase = "idle";
    this.render();
  }

  doReset() {
    if (!this.ui.everReady) return;
    this.say("");
    this.startEpisode();
    this.render();
  }

  startEpisode() {
    const { ui } = this;
    this.pendingSet = {};
    this.lastSent = { ...ui.params };
    this.socket.reset({ ...ui.params });
    ui.phase = "idle";
    ui.summary = null;
    ui.frames = [];
    ui.step = 0;
  }

  doEvaluate() {
    const { ui } = this;
    if (!ui.everReady || ui.pending) return;
    const args = { ...ui.params, ...this.evaluate.args };
    ui.evalArgs = args;
    ui.evalProgress = { done: 0, total: 1 };
    this.doCommand("evaluate", args);
  }

  doCommand(name, args) {
    const { ui } = this;
    if (!ui.everReady || ui.pending) return;
    this.say("");
    this.flushSet();
    ui.pending = name;
    if (this.module.stateCommands?.includes(name) && ui.phase === "running") ui.phase = "idle";
    this.socket.command(name, args);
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
      this.toggleRun();
    } else if (key === "r") {
      e.preventDefault();
      this.doReset();
    } else if (key === "s") {
      e.preventDefault();
      this.doStep();
    }
  }

  /** Sliders call this as they move: changes are merged and sent at most every 80 ms. */
  queueSet(name, value, now = false) {
    this.pendingSet[name] = value;
    if (!this.ui.everReady) return;
    const wait = this.lastSetAt + SET_THROTTLE_MS - performance.now();
    if (now || wait <= 0) { this.flushSet(); return; }
    if (!this.setTimer) this.setTimer = setTimeout(() => this.flushSet(), wait);
  }

  flushSet() {
    clearTimeout(this.setTimer);
    this.setTimer = null;
    // skip values the server already has (a slider's `change` repeats its last `input`)
    const changes = Object.fromEntries(Object.entries(this.pendingSet)
      .filter(([k, v]) => this.lastSent[k] !== v));
    this.pendingSet = {};
    if (!Object.keys(changes).length) return;
    this.socket.set(changes);
    Object.assign(this.lastSent, changes);
    this.lastSetAt = performance.now();
    this.dirty = true;
    this.schedule();
  }

  // ---- socket messages ---------------------------------------------------------------------
  onConn(state, info) {
    const { ui } = this;
    ui.conn = state;
    if (state === ConnState.RECONNECTING && ui.everReady) {
      this.say("The connection dropped; reconnecting…", "error");
      if (ui.phase === "running") ui.phase = "idle";
    } else if (state === ConnState.CLOSED && info.final) {
      if (!ui.everReady) {
        this.destroy();
        placeholder(this.el, { kicker: "Live simulation", title: ui.title,
                               text: "This simulation is not available on this server yet." });
        return;
      }
      this.say("The server closed the connection. Reload the page to start again.", "error");
      ui.phase = "idle";
    }
    this.render();
  }

  onReady(m) {
    const { ui } = this;
    const reconnect = ui.everReady;
    ui.everReady = true;
    ui.schema = m.schema || ui.schema;
    ui.commands = m.commands || ui.commands;
    ui.scene = m.scene || {};
    ui.training = null;
    if (!reconnect) {
      // keep anything the student moved while the models were training
      ui.params = { ...m.params, ...this.pendingSet };
      this.buildControls();
    }
    this.socket.clearQueue();
    // the server starts an episode without a frame; ask for one with the current params
    this.startEpisode();
    if (reconnect) this.say("Reconnected; the episode was restarted.");
    this.dirty = true;
    this.render();
  }

  onFrame(m) {
    const { ui } = this;
    if (m.step === 0 || m.step < ui.step) ui.frames = [];
    ui.state = m.state;
    ui.step = m.step;
    ui.frames.push(m.state);
    if (ui.frames.length > MAX_FRAMES) ui.frames.splice(0, ui.frames.length - MAX_FRAMES);
    if (m.step === 0 && ui.phase === "done") ui.phase = "idle";
    this.dirty = true;
    this.schedule();
    this.renderStatus();
  }

  onDone(m) {
    this.ui.summary = m.summary;
    this.ui.phase = "done";
    this.dirty = true;
    this.render();
  }

  onProgress(m) {
    const { ui } = this;
    ui.progress = m;
    if (!ui.everReady) {
      ui.training = m;
      ui.phase = "training";
    } else if (ui.pending === "evaluate") {
      ui.evalProgress = { done: m.done, total: m.total };
    }
    this.dirty = true;
    this.render();
  }

  onResult(m) {
    const { ui } = this;
    ui.results = { ...ui.results, [m.name]: m.data };
    if (m.name === "evaluate") {
      ui.evalData = m.data;
      ui.evalProgress = null;
    }
    if (ui.pending === m.name) ui.pending = null;
    this.dirty = true;
    this.render();
  }

  onError(m) {
    const { ui } = this;
    // an error while a command is pending is that command's answer (busy, bad args, failure)
    if (ui.pending && ["bad_params", "unknown_command", "busy"].includes(m.code)) {
      if (ui.pending === "evaluate") ui.evalProgress = null;
      ui.pending = null;
    }
    if (m.code === "busy" && !ui.everReady) return;   // training: the overlay already says so
    if (/episode has ended/.test(m.message || "")) ui.phase = "done";
    this.say(m.message || `The server refused that (${m.code}).`, "error");
    this.render();
  }

  // ---- rendering -------------------------------------------------------------------------
  view() {
    const { ui } = this;
    return {
      width: this.cssWidth, height: this.cssHeight, scene: ui.scene, state: ui.state,
      frames: ui.frames, params: ui.params, results: ui.results, progress: ui.progress,
      summary: ui.summary, step: ui.step, phase: ui.phase,
    };
  }

  render() {
    const { ui } = this;
    const ready = ui.everReady && ui.conn === ConnState.OPEN;
    this.connEl.dataset.state = ui.conn;
    this.connEl.textContent = {
      open: "live", connecting: "connecting", reconnecting: "reconnecting", closed: "offline",
    }[ui.conn] || ui.conn;
    this.runBtn.textContent = ui.phase === "running" ? "Pause" : "Run";
    this.runBtn.setAttribute("aria-pressed", String(ui.phase === "running"));
    for (const b of [this.runBtn, this.stepBtn, this.resetBtn]) b.disabled = !ready;
    for (const b of this.extraBtns) b.disabled = !ready || !!ui.pending;
    this.evalBtn.disabled = !ready || !!ui.pending;
    this.renderOverlay();
    this.renderStatus();
    this.renderEval();
    this.schedule();
  }

  renderOverlay() {
    const { ui } = this;
    let content = null;
    if (ui.phase === "training" && ui.training) {
      const t = ui.training;
      const task = String(t.task).replace(/^training:\s*/, "");
      content = [
        h("div", { class: "sim-overlay-title" }, "Training the policies from demonstrations…"),
        progressBar(t.done, t.total, `${task} · ${pct(t.done, t.total)}`),
        h("p", { class: "progress-label" }, "This happens once; later visits start at once."),
      ];
    } else if (!ui.everReady) {
      content = [h("div", { class: "sim-overlay-title" },
        ui.conn === ConnState.RECONNECTING ? "Reaching the simulation server…" : "Connecting…")];
    }
    this.overlay.hidden = !content;
    if (content) this.overlay.replaceChildren(h("div", { class: "sim-overlay-box" }, content));
  }

  renderStatus() {
    const { ui } = this;
    let text;
    let detail = "";
    let kind = "info";
    if (ui.message) {
      text = ui.message;
      kind = ui.messageKind;
    } else if (!ui.everReady) {
      text = ui.phase === "training" ? "Training the policies — the simulation starts when they are ready."
                                     : "Connecting to the simulation…";
    } else {
      text = {
        running: "Running",
        idle: ui.step ? "Paused" : "Ready — press Run",
        done: "Episode over — Run starts a new one",
      }[ui.phase] || "";
      if (ui.pending && ui.pending !== "evaluate") text += ` · ${humanize(ui.pending)}…`;
    }
    if (ui.everReady && ui.state) {
      let extra = "";
      if (typeof this.module.status === "function") {
        try { extra = this.module.status(this.view()) || ""; }
        catch (e) { console.error(`sim ${ui.sim}: status() failed`, e); }
      }
      detail = extra || (ui.step ? `step ${ui.step}` : "");
    }
    if (this.statusEl.textContent !== text) this.statusEl.textContent = text;
    const d = detail ? ` · ${detail}` : "";
    if (this.detailEl.textContent !== d) this.detailEl.textContent = d;
    this.statusLine.classList.toggle("is-error", kind === "error");
  }

  renderEval() {
    const { ui } = this;
    const show = ui.evalProgress || ui.evalData;
    this.evalBox.hidden = !show;
    if (!show) return;
    const key = ui.evalProgress ? `p${ui.evalProgress.done}/${ui.evalProgress.total}` : "data";
    if (this.evalKey === key && this.evalShown === ui.evalData) return;
    this.evalKey = key;
    this.evalShown = ui.evalData;
    const parts = [h("h4", {}, this.evaluate.label.replace(/^Run |^Draw /, "Results over "))];
    if (ui.evalArgs) parts.push(h("p", { class: "widget-note" }, describeArgs(ui.evalArgs, ui.schema)));
    if (ui.evalProgress) {
      const { done, total } = ui.evalProgress;
      parts.push(progressBar(done, total, `Evaluating… ${done} of ${total}`));
    }
    if (ui.evalData && !ui.evalProgress) {
      let tables = [];
      try { tables = evaluateTables(this.module, ui.evalData); }
      catch (e) { console.error(`sim ${ui.sim}: evaluateTable() failed`, e); }
      parts.push(h("div", { class: "eval-tables" },
        tables.map((t) => h("div", { class: "table-scroll" }, tableElement(t)))));
    }
    this.evalBox.replaceChildren(...parts);
  }

  resize() {
    const w = Math.max(1, Math.round(this.stage.clientWidth));
    const aspect = this.module.aspect || 16 / 9;
    const maxH = Math.max(240, window.innerHeight * 0.7);
    const hgt = Math.max(160, Math.min(Math.round(w / aspect), Math.round(maxH)));
    const dpr = window.devicePixelRatio || 1;
    if (w === this.cssWidth && hgt === this.cssHeight && dpr === this.dpr) return;
    this.cssWidth = w;
    this.cssHeight = hgt;
    this.dpr = dpr;
    this.canvas.style.height = `${hgt}px`;
    this.canvas.width = Math.round(w * dpr);
    this.canvas.height = Math.round(hgt * dpr);
    this.dirty = true;
    this.schedule();
  }

  // repaint on the next animation frame; a widget scrolled out of view repaints at most
  // once a second (it still streams, and is current when scrolled back or printed)
  schedule() {
    if (this.rafId || !this.dirty) return;
    if (!this.visible && this.painted) {
      if (!this.idleTimer) this.idleTimer = setTimeout(() => { this.idleTimer = 0; this.frame(); }, 1000);
      return;
    }
    this.frame();
  }

  frame() {
    if (this.rafId) return;
    this.rafId = requestAnimationFrame(() => {
      this.rafId = 0;
      this.paint();
    });
  }

  paint() {
    if (!this.dirty) return;
    this.dirty = false;
    this.painted = true;
    const ctx = this.ctx;
    ctx.setTransform(this.dpr, 0, 0, this.dpr, 0, 0);
    const view = this.view();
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
    this.visObs?.disconnect();
    cancelAnimationFrame(this.rafId);
    clearTimeout(this.idleTimer);
  }
}

// ---- small helpers ---------------------------------------------------------------------------

function progressBar(done, total, text) {
  const bar = h("div", { class: "progress", role: "progressbar", "aria-valuemin": 0,
                         "aria-valuemax": total || 1, "aria-valuenow": done || 0 },
                h("span", { style: `width:${Math.min(100, (100 * (done || 0)) / (total || 1))}%` }));
  return h("div", {}, [bar, h("p", { class: "progress-label" }, text)]);
}

const pct = (done, total) => `${Math.round((100 * (done || 0)) / (total || 1))} %`;

function describeArgs(args, schema) {
  const parts = Object.entries(args)
    .filter(([k]) => schema[k] && schema[k].type !== "choice")
    .map(([k, v]) => `${schema[k].label || humanize(k)} ${typeof v === "number" ? +v.toPrecision(4) : v}`);
  return parts.length ? `At the current settings: ${parts.join(", ")}. Every method, same seeds.`
                      : "Every method, same seeds.";
}

export { initialState as _initialState };
