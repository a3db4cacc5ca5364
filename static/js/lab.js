// The code-lab widget: an editor preloaded with the starter (the draft is kept in
// localStorage), Submit / Reset, the graded result with one row per test and an outcome plot,
// and the student's submission history. Mounted by chapter.js into
// <div class="lab-widget" data-lab="ID"></div>.

import { h } from "./dom.js";
import { drawOutcome, outcomeHeight } from "./labplots.js";

const INDENT = "    ";
const CSS_HREF = "/static/css/lab.css";

function ensureStyles() {
  if (document.querySelector(`link[href="${CSS_HREF}"]`)) return;
  document.head.appendChild(h("link", { rel: "stylesheet", href: CSS_HREF }));
}

function storage() {
  try { return window.localStorage; } catch { return null; }
}

const draftKey = (labId) => `lecture.lab.${labId}.draft`;

function fmtScore(v) {
  return Number.isInteger(v) ? String(v) : v.toFixed(2).replace(/0+$/, "").replace(/\.$/, "");
}

function fmtWhen(iso) {
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  return d.toLocaleString(undefined, { month: "short", day: "numeric", hour: "2-digit", minute: "2-digit" });
}

// ---- a small, safe Markdown renderer for the instructions ------------------------------------

function escapeHtml(s) {
  return s.replace(/&/g, "&amp;").replace(/</g, "&lt;").replace(/>/g, "&gt;").replace(/"/g, "&quot;");
}

function inline(s) {
  return escapeHtml(s)
    .replace(/`([^`]+)`/g, "<code>$1</code>")
    .replace(/\*\*([^*]+)\*\*/g, "<strong>$1</strong>")
    .replace(/(^|[^*])\*([^*]+)\*/g, "$1<em>$2</em>");
}

/** Markdown subset: headings, paragraphs, fenced code, bullet lists, pipe tables. */
export function renderMarkdown(md) {
  const out = [];
  const lines = md.replace(/\r\n/g, "\n").split("\n");
  let i = 0;
  while (i < lines.length) {
    const line = lines[i];
    if (line.startsWith("```")) {
      const code = [];
      for (i++; i < lines.length && !lines[i].startsWith("```"); i++) code.push(lines[i]);
      i++;
      out.push(`<pre><code>${escapeHtml(code.join("\n"))}</code></pre>`);
    } else if (/^#{1,6} /.test(line)) {
      const level = Math.min(6, line.match(/^#+/)[0].length + 2);   // # → h3 inside a widget
      out.push(`<h${level}>${inline(line.replace(/^#+ /, ""))}</h${level}>`);
      i++;
    } else if (/^\s*[-*] /.test(line)) {
      const items = [];
      while (i < lines.length && /^\s*[-*] /.test(lines[i])) {
        let item = lines[i].replace(/^\s*[-*] /, "");
        for (i++; i < lines.length && /^\s{2,}\S/.test(lines[i]) && !/^\s*[-*] /.test(lines[i]); i++) item += " " + lines[i].trim();
        items.push(`<li>${inline(item)}</li>`);
      }
      out.push(`<ul>${items.join("")}</ul>`);
    } else if (line.startsWith("|")) {
      const rows = [];
      while (i < lines.length && lines[i].startsWith("|")) rows.push(lines[i++]);
      const cells = (r) => r.replace(/^\||\|$/g, "").split("|").map((c) => c.trim());
      const body = rows.filter((r) => !/^\|[\s:|-]+\|$/.test(r));
      const [head, ...rest] = body;
      out.push(`<table><thead><tr>${cells(head).map((c) => `<th>${inline(c)}</th>`).join("")}</tr></thead><tbody>` +
               rest.map((r) => `<tr>${cells(r).map((c) => `<td>${inline(c)}</td>`).join("")}</tr>`).join("") +
               "</tbody></table>");
    } else if (!line.trim()) {
      i++;
    } else {
      const para = [];
      while (i < lines.length && lines[i].trim() && !/^(#{1,6} |```|\||\s*[-*] )/.test(lines[i])) para.push(lines[i++]);
      out.push(`<p>${inline(para.join(" "))}</p>`);
    }
  }
  return out.join("\n");
}

// ---- the editor ------------------------------------------------------------------------------

function lineStart(text, pos) {
  return text.lastIndexOf("\n", pos - 1) + 1;
}

/** A textarea with a line-number gutter; Tab / Shift+Tab indent, Ctrl/Cmd+Enter submits. */
function makeEditor({ value, onChange, onSubmit, labelText }) {
  const gutter = h("pre", { class: "lab-gutter", "aria-hidden": "true" });
  const ta = h("textarea", { class: "lab-code", spellcheck: "false", autocapitalize: "off",
                             autocomplete: "off", wrap: "off", "aria-label": labelText });
  ta.value = value;
  let escaped = false;   // Esc, then Tab, leaves the editor (keyboard users must not be trapped)

  function renumber() {
    const n = ta.value.split("\n").length;
    if (gutter.dataset.n !== String(n)) {
      gutter.textContent = Array.from({ length: n }, (_, k) => k + 1).join("\n");
      gutter.dataset.n = String(n);
    }
    gutter.scrollTop = ta.scrollTop;
  }

  function replaceRange(start, end, text, selStart, selEnd) {
    ta.setRangeText(text, start, end, "preserve");
    ta.setSelectionRange(selStart, selEnd);
    ta.dispatchEvent(new Event("input", { bubbles: true }));
  }

  function indent(dedent) {
    const { selectionStart: s, selectionEnd: e, value: v } = ta;
    const from = lineStart(v, s);
    const multi = v.slice(s, e).includes("\n");
    if (!dedent && !multi) {
      replaceRange(s, e, INDENT, s + INDENT.length, s + INDENT.length);
      return;
    }
    const to = e > s && v[e - 1] === "\n" ? e - 1 : e;
    const block = v.slice(from, to);
    const lines = block.split("\n");
    let firstDelta = 0;
    const changed = lines.map((l, k) => {
      if (!dedent) { if (k === 0) firstDelta = INDENT.length; return INDENT + l; }
      const strip = l.match(/^ {1,4}/)?.[0].length || 0;
      if (k === 0) firstDelta = -strip;
      return l.slice(strip);
    }).join("\n");
    const delta = changed.length - block.length;
    replaceRange(from, to, changed, Math.max(from, s + firstDelta), Math.max(from, e + delta));
  }

  ta.addEventListener("keydown", (ev) => {
    if (ev.key === "Escape") { escaped = true; return; }
    if (ev.key === "Enter" && (ev.ctrlKey || ev.metaKey)) {
      ev.preventDefault();
      onSubmit();
      return;
    }
    if (ev.key === "Tab" && !escaped && !ev.altKey && !ev.ctrlKey && !ev.metaKey) {
      ev.preventDefault();
      indent(ev.shiftKey);
      return;
    }
    if (ev.key === "Enter" && !ev.shiftKey) {
      // keep the current line's indentation, one level more after a colon
      const { selectionStart: s, selectionEnd: e, value: v } = ta;
      const cur = v.slice(lineStart(v, s), s);
      let lead = cur.match(/^ */)[0];
      if (/:\s*$/.test(cur)) lead += INDENT;
      ev.preventDefault();
      replaceRange(s, e, "\n" + lead, s + 1 + lead.length, s + 1 + lead.length);
      return;
    }
    escaped = false;
  });
  ta.addEventListener("blur", () => { escaped = false; });
  ta.addEventListener("input", () => { renumber(); onChange(ta.value); });
  ta.addEventListener("scroll", () => { gutter.scrollTop = ta.scrollTop; });
  const wrap = h("div", { class: "lab-editor" }, [gutter, ta]);
  renumber();
  return {
    el: wrap, textarea: ta,
    get value() { return ta.value; },
    set value(v) { ta.value = v; renumber(); onChange(v); },
  };
}

// ---- the widget ------------------------------------------------------------------------------

export async function mountLab(el, api) {
  ensureStyles();
  const labId = el.dataset.lab;
  el.replaceChildren(h("div", { class: "widget-card lab-card" }, h("p", { class: "widget-note" }, "Loading the lab…")));
  const lab = await api.fetchJSON(`/api/labs/${encodeURIComponent(labId)}`);
  const store = storage();
  const saved = store?.getItem(draftKey(labId));

  const status = h("p", { class: "lab-status", role: "status", "aria-live": "polite" });
  let saveTimer = null;
  const editor = makeEditor({
    value: saved ?? lab.starter_code,
    labelText: `Your code for ${lab.title}`,
    onChange: (v) => {
      clearTimeout(saveTimer);
      saveTimer = setTimeout(() => store?.setItem(draftKey(labId), v), 300);
    },
    onSubmit: () => submit(),
  });

  const submitBtn = h("button", { type: "button", class: "primary", "data-action": "submit",
                                  title: "Submit for grading (Ctrl+Enter)" }, "Submit");
  const resetBtn = h("button", { type: "button", "data-action": "reset" }, "Reset to starter");
  const result = h("section", { class: "lab-result", hidden: true, "aria-label": "Result" });
  const historyList = h("ol", { class: "lab-history-list" });
  const history = h("details", { class: "lab-history" }, [
    h("summary", {}, "Your submissions"), historyList]);

  const instructions = h("details", { class: "lab-instructions" }, [
    h("summary", {}, "Instructions"),
  ]);
  const instrBody = h("div", { class: "lab-instructions-body" });
  instrBody.innerHTML = renderMarkdown(lab.instructions.replace(/^# .*\n/, ""));
  instructions.appendChild(instrBody);

  const card = h("div", { class: "widget-card lab-card" }, [
    h("div", { class: "widget-head" }, [
      h("div", {}, [h("span", { class: "widget-kicker" }, `Coding lab · ${fmtScore(lab.max_score)} points`),
                    h("h3", { class: "widget-title" }, lab.title)]),
      h("span", { class: "lab-functions" }, lab.functions.map((f) => h("code", {}, `${f}()`))),
    ]),
    instructions,
    editor.el,
    h("div", { class: "lab-actions" }, [
      submitBtn, resetBtn,
      h("span", { class: "lab-hint" }, "Tab indents · Shift+Tab dedents · Ctrl/⌘+Enter submits · Esc then Tab leaves the editor"),
    ]),
    status,
    result,
    history,
  ]);
  el.replaceChildren(card);
  el.dataset.state = "ready";

  let busy = false;
  let shown = null;       // the result on display (for redraws)
  let canvas = null;

  function setStatus(text, kind = "") {
    status.textContent = text;
    status.dataset.kind = kind;
  }

  function redraw() {
    if (!canvas || !shown?.outcome) return;
    const width = canvas.parentElement.clientWidth;
    if (!width) return;
    const height = outcomeHeight(shown.outcome, width);
    const dpr = window.devicePixelRatio || 1;
    canvas.style.height = `${height}px`;
    canvas.width = Math.round(width * dpr);
    canvas.height = Math.round(height * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    drawOutcome(ctx, { width, height }, shown.outcome);
  }

  function showResult(res, { fromHistory = false } = {}) {
    shown = res;
    result.hidden = false;
    const full = res.score >= res.max_score;
    const rows = res.tests.map((t) => {
      const state = t.score >= t.max_score ? "pass" : t.score > 0 ? "partial" : "fail";
      return h("li", { class: `lab-test lab-test-${state}` }, [
        h("div", { class: "lab-test-head" }, [
          h("span", { class: "lab-test-mark", "aria-hidden": "true" }, state === "pass" ? "✓" : state === "partial" ? "◐" : "✗"),
          h("span", { class: "lab-test-name" }, t.name),
          h("span", { class: "lab-test-score" }, `${fmtScore(t.score)} / ${fmtScore(t.max_score)}`),
        ]),
        h("p", { class: "lab-test-output" }, t.output),
      ]);
    });
    canvas = res.outcome ? h("canvas", { class: "lab-plot", role: "img",
                                         "aria-label": "Outcome of your code" }) : null;
    const heading = res.status === "graded" ? (full ? "Full marks" : "Graded")
      : res.status === "error" ? "Your code did not run" : "Not graded";
    result.replaceChildren(...[
      h("div", { class: `lab-score lab-score-${full ? "full" : res.status}` }, [
        h("span", { class: "lab-score-value" }, `${fmtScore(res.score)} / ${fmtScore(res.max_score)}`),
        h("span", { class: "lab-score-label" }, heading),
        h("span", { class: "lab-score-meta" },
          `${fromHistory ? "submitted " + fmtWhen(res.created_at) + " · " : ""}graded in ${res.execution_time.toFixed(2)} s`),
      ]),
      res.message ? h("p", { class: "lab-message" }, res.message) : null,
      canvas ? h("div", { class: "lab-plot-wrap" }, canvas) : null,
      h("ol", { class: "lab-tests" }, rows),
      fromHistory && res.code ? h("button", { type: "button", class: "link", "data-action": "load" }, "Load this code into the editor") : null,
    ].filter(Boolean));
    result.querySelector('[data-action="load"]')?.addEventListener("click", () => {
      editor.value = res.code;
      store?.setItem(draftKey(labId), res.code);
      setStatus("Loaded that submission's code into the editor.");
    });
    redraw();
  }

  async function loadHistory() {
    let items = [];
    try { items = await api.fetchJSON(`/api/labs/${encodeURIComponent(labId)}/submissions`); } catch { items = []; }
    historyList.replaceChildren(...items.map((s) => {
      const b = h("button", { type: "button", class: "lab-history-item", "data-id": s.id }, [
        h("span", { class: "lab-history-score" }, `${fmtScore(s.score)} / ${fmtScore(s.max_score)}`),
        h("span", { class: "lab-history-when" }, fmtWhen(s.created_at)),
        s.status !== "graded" ? h("span", { class: "lab-history-status" }, s.status) : null,
      ]);
      b.addEventListener("click", async () => {
        try {
          showResult(await api.fetchJSON(`/api/submissions/${encodeURIComponent(s.id)}`), { fromHistory: true });
          result.scrollIntoView({ block: "nearest", behavior: "smooth" });
        } catch (e) { setStatus(e.detail || e.message, "error"); }
      });
      return h("li", {}, b);
    }));
    history.hidden = items.length === 0;
    const best = items.reduce((m, s) => Math.max(m, s.score), -1);
    history.querySelector("summary").textContent =
      items.length ? `Your submissions (${items.length}, best ${fmtScore(best)} / ${fmtScore(lab.max_score)})` : "Your submissions";
  }

  async function submit() {
    if (busy) return;
    busy = true;
    submitBtn.disabled = true;
    setStatus("Grading… your code runs in a sandbox on the server.", "busy");
    try {
      const res = await api.fetchJSON(`/api/labs/${encodeURIComponent(labId)}/submissions`,
                                       { method: "POST", body: { code: editor.value }, student: true });
      showResult(res);
      setStatus(res.status === "graded" ? `Scored ${fmtScore(res.score)} of ${fmtScore(res.max_score)}.` : res.message || "Not graded.",
                res.score >= res.max_score ? "ok" : "");
      loadHistory();
    } catch (e) {
      setStatus(e.detail || e.message || "Submitting failed.", "error");
    } finally {
      busy = false;
      submitBtn.disabled = false;
    }
  }

  submitBtn.addEventListener("click", submit);
  resetBtn.addEventListener("click", () => {
    if (editor.value !== lab.starter_code && !window.confirm("Replace your code with the starter code? Your draft will be lost.")) return;
    editor.value = lab.starter_code;
    store?.removeItem(draftKey(labId));
    setStatus("Back to the starter code.");
  });
  if ("ResizeObserver" in window) new ResizeObserver(() => redraw()).observe(result);
  history.hidden = true;
  loadHistory();
  return { submit, editor };
}

export default mountLab;
