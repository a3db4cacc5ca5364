// The DOM of a sim widget: its card, canvas, controls, buttons, status line, overlay and
// evaluate table, built from the manifest and written from the state table (simstate.js).
// It holds no state of its own beyond its elements; clicks go to the `on` handlers.

import { color } from "./draw.js";
import { evaluateTables, tableElement } from "./evaltable.js";
import { h } from "./dom.js";
import { buildControls } from "./controls.js";
import { Conn, commandButtons, describeArgs, labels, statusText } from "./simstate.js";

export class SimView {
  /** `on`: {run, step, reset, evaluate, command(name), param(name, value, now), key(e)}. */
  constructor(el, ui, module, on) {
    this.el = el;
    this.module = module;
    this.on = on;
    /** commands answered by a control of their own (e.g. the 3-D view): no generic button */
    this.ownControls = new Set();
    el.replaceChildren();
    el.dataset.state = "live";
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
    this.spacer = h("span", { class: "spacer" });
    this.commandBtns = [];
    this.evalBtn = h("button", { type: "button", "data-action": "evaluate" }, "");
    // the phase and messages are announced; the per-frame detail (step counts) is not
    this.statusEl = h("span", { role: "status", "aria-live": "polite" });
    this.detailEl = h("span", { class: "sim-detail" });
    this.statusLine = h("p", { class: "sim-status" }, [this.statusEl, this.detailEl]);
    this.evalBox = h("div", { class: "sim-eval", hidden: "" });
    this.extrasBox = h("div", { class: "sim-extras" });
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
        this.runBtn, this.stepBtn, this.resetBtn, this.spacer, this.evalBtn,
      ]),
      this.statusLine,
      this.extrasBox,
      h("p", { class: "sim-keys", id: keysId }, [
        "Keys when focused: ", h("kbd", {}, "Space"), " run / pause · ",
        h("kbd", {}, "S"), " step · ", h("kbd", {}, "R"), " reset",
      ]),
      this.evalBox,
    ]);
    el.appendChild(this.card);
    this.runBtn.addEventListener("click", () => on.run());
    this.stepBtn.addEventListener("click", () => on.step());
    this.resetBtn.addEventListener("click", () => on.reset());
    this.evalBtn.addEventListener("click", () => on.evaluate());
    this.card.addEventListener("keydown", (e) => on.key(e));
    this.build(ui);
  }

  /** (Re)build what the manifest decides: controls, command buttons, evaluate's label. */
  build(ui) {
    this.manifest = ui.manifest;
    this.syncControls = buildControls(this.controls, ui.sim, ui.manifest.params || {}, ui.params,
                                      this.on.param, labels(ui));
    for (const b of this.commandBtns) b.remove();
    this.commandBtns = commandButtons(ui.manifest).filter((c) => !this.ownControls.has(c.name)).map((c) => {
      const b = h("button", { type: "button", "data-command": c.name, title: c.help || null }, c.label);
      b.addEventListener("click", () => this.on.command(c.name));
      return b;
    });
    this.spacer.before(...this.commandBtns);     // siblings of Run, Step and Reset
    this.evalBtn.textContent = ui.manifest.evaluate?.label || "Evaluate";
    this.evalKey = null;
  }

  size() {
    const w = Math.max(1, Math.round(this.stage.clientWidth));
    const aspect = this.module.aspect || 16 / 9;
    const maxH = Math.max(240, window.innerHeight * 0.7);
    const hgt = Math.max(160, Math.min(Math.round(w / aspect), Math.round(maxH)));
    const dpr = window.devicePixelRatio || 1;
    if (w === this.width && hgt === this.height && dpr === this.dpr) return false;
    this.width = w;
    this.height = hgt;
    this.dpr = dpr;
    this.canvas.style.height = `${hgt}px`;
    this.canvas.width = Math.round(w * dpr);
    this.canvas.height = Math.round(hgt * dpr);
    return true;
  }

  render(ui) {
    if (ui.manifest !== this.manifest) this.build(ui);
    const ready = ui.everReady && ui.conn === Conn.OPEN;
    this.connEl.dataset.state = ui.conn;
    this.connEl.textContent = {
      open: "live", connecting: "connecting", reconnecting: "reconnecting", closed: "offline",
    }[ui.conn] || ui.conn;
    this.runBtn.textContent = ui.phase === "running" ? "Pause" : "Run";
    this.runBtn.setAttribute("aria-pressed", String(ui.phase === "running"));
    for (const b of [this.runBtn, this.stepBtn, this.resetBtn]) b.disabled = !ready;
    for (const b of this.commandBtns) b.disabled = !ready || !!ui.pending;
    this.evalBtn.disabled = !ready || !!ui.pending;
    this.renderOverlay(ui);
    this.renderStatus(ui);
    this.renderEval(ui);
  }

  renderOverlay(ui) {
    let content = null;
    if (ui.phase === "training" && ui.training) {
      const t = ui.training;
      content = [
        h("div", { class: "sim-overlay-title" }, "Training the policies from demonstrations…"),
        progressBar(t.done, t.total, `${t.task} · ${pct(t.done, t.total)}`),
        h("p", { class: "progress-label" }, "This happens once; later visits start at once."),
      ];
    } else if (!ui.everReady) {
      content = [h("div", { class: "sim-overlay-title" },
        ui.conn === Conn.RECONNECTING ? "Reaching the simulation server…" : "Connecting…")];
    }
    this.overlay.hidden = !content;
    if (content) this.overlay.replaceChildren(h("div", { class: "sim-overlay-box" }, content));
  }

  renderStatus(ui, detail = "") {
    const [text, kind] = statusText(ui);
    if (this.statusEl.textContent !== text) this.statusEl.textContent = text;
    const d = detail ? ` · ${detail}` : "";
    if (this.detailEl.textContent !== d) this.detailEl.textContent = d;
    this.statusLine.classList.toggle("is-error", kind === "error");
  }

  renderEval(ui) {
    const show = ui.evalProgress || ui.evalData;
    this.evalBox.hidden = !show;
    if (!show) return;
    const key = ui.evalProgress ? `p${ui.evalProgress.done}/${ui.evalProgress.total}` : "data";
    if (this.evalKey === key && this.evalShown === ui.evalData) return;
    this.evalKey = key;
    this.evalShown = ui.evalData;
    const parts = [h("h4", {}, ui.manifest.evaluate?.heading || "Results")];
    if (ui.evalArgs) parts.push(h("p", { class: "widget-note" }, describeArgs(ui, ui.evalArgs)));
    if (ui.evalProgress) {
      const { done, total } = ui.evalProgress;
      parts.push(progressBar(done, total, `Evaluating… ${done} of ${total}`));
    }
    if (ui.evalData && !ui.evalProgress) {
      let tables = [];
      try { tables = evaluateTables(this.module, ui.evalData, labels(ui)); }
      catch (e) { console.error(`sim ${ui.sim}: evaluateTable() failed`, e); }
      parts.push(h("div", { class: "eval-tables" },
        tables.map((t) => h("div", { class: "table-scroll" }, tableElement(t)))));
    }
    this.evalBox.replaceChildren(...parts);
  }
}

function progressBar(done, total, text) {
  const bar = h("div", { class: "progress", role: "progressbar", "aria-valuemin": 0,
                         "aria-valuemax": total || 1, "aria-valuenow": done || 0 },
                h("span", { style: `width:${Math.min(100, (100 * (done || 0)) / (total || 1))}%` }));
  return h("div", {}, [bar, h("p", { class: "progress-label" }, text)]);
}

const pct = (done, total) => `${Math.round((100 * (done || 0)) / (total || 1))} %`;
