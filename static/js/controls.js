// A sim's parameter controls, built from the manifest's params (choices named by its labels): a slider with its live value
// for a bounded float/int, a segmented toggle for a choice, a checkbox for a bool.

import { h } from "./dom.js";
import { humanize } from "./simstate.js";

/**
 * Fill `container` with one control per schema entry. `onChange(name, value, now)` is called
 * as a control moves (`now` = send at once rather than throttled). Returns `sync()`, which
 * writes `params` back into the controls.
 */
export function buildControls(container, simId, schema, params, onChange, labels = {}) {
  container.replaceChildren();
  const inputs = {};
  for (const [name, p] of Object.entries(schema)) {
    const label = p.label || humanize(name);
    const id = `sim-${simId}-${name}`;
    const help = p.help ? h("span", { class: "control-help" }, p.help) : null;
    let control;
    if ((p.type === "float" || p.type === "int") && p.min != null && p.max != null) {
      const step = p.type === "int" ? 1 : niceStep((p.max - p.min) / 200);
      const out = h("output", { class: "control-value", for: id });
      const input = h("input", { type: "range", id, min: p.min, max: p.max, step, value: params[name] });
      input.addEventListener("input", () => {
        const v = p.type === "int" ? parseInt(input.value, 10) : parseFloat(input.value);
        out.textContent = formatParam(v, step);
        onChange(name, v, false);
      });
      input.addEventListener("change", () => onChange(name, params[name], true));
      inputs[name] = { input, out, step };
      control = h("div", { class: "control" }, [
        h("label", { class: "control-label", for: id }, [h("span", {}, label), out]), input, help,
      ]);
    } else if (p.type === "choice") {
      const group = h("div", { class: "segmented", role: "radiogroup", "aria-label": label });
      const radios = (p.choices || []).map((c) => {
        const r = h("input", { type: "radio", name: id, value: c });
        r.addEventListener("change", () => { if (r.checked) onChange(name, c, true); });
        group.appendChild(h("label", {}, [r, h("span", {}, humanize(c, labels))]));
        return r;
      });
      inputs[name] = { radios };
      control = h("div", { class: "control" }, [
        h("span", { class: "control-label" }, h("span", {}, label)), group, help,
      ]);
    } else if (p.type === "bool") {
      const input = h("input", { type: "checkbox", id });
      input.addEventListener("change", () => onChange(name, input.checked, true));
      inputs[name] = { checkbox: input };
      control = h("div", { class: "control" }, [h("label", { class: "switch", for: id }, [input, label]), help]);
    } else {
      continue;  // an unbounded number gets no slider; the sim's default stands
    }
    container.appendChild(control);
  }
  const sync = () => {
    for (const [name, c] of Object.entries(inputs)) {
      const v = params[name];
      if (c.input) { c.input.value = v; c.out.textContent = formatParam(v, c.step); }
      if (c.radios) c.radios.forEach((r) => { r.checked = r.value === v; });
      if (c.checkbox) c.checkbox.checked = !!v;
    }
  };
  sync();
  return sync;
}

/** A round slider step near `raw`: 1, 2 or 5 times a power of ten. */
export function niceStep(raw) {
  if (!(raw > 0)) return 0.01;
  const mag = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw);
}

export function formatParam(v, step) {
  if (typeof v !== "number") return String(v);
  const decimals = Math.max(0, Math.min(6, -Math.floor(Math.log10(step || 1))));
  return v.toFixed(decimals);
}
