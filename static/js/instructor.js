// The instructor's dashboard (/instructor): progress matrix, live panel, quiz item analysis,
// lab histograms with regrade, submissions browser and gradebook downloads. Everything a
// student typed (names, code, feedback) goes into the page as text, never as HTML. Refreshes
// update only the nodes whose content changed, so a class of hundreds stays cheap to watch.

import { h } from "./dom.js";

const TOKEN_KEY = "lecture.instructor-token";
const LIVE_EVERY_MS = 3000;
const ROSTER_EVERY_MS = 15000;
const PAGE_SIZE = 25;

const $ = (id) => document.getElementById(id);
const store = (() => { try { return window.sessionStorage; } catch { return null; } })();
const state = { roster: null, quizzes: null, subsOffset: 0, subsTotal: 0, selected: null,
                timers: [], rows: new Map(), liveTiles: new Map(), liveItems: new Map() };

class Refused extends Error {
  constructor(status, detail) { super(detail); this.status = status; }
}

async function api(path, { method = "GET", raw = false } = {}) {
  const token = store?.getItem(TOKEN_KEY);
  let res;
  try {
    res = await fetch(path, { method, headers: { Authorization: `Bearer ${token}`, Accept: "application/json" } });
  } catch {
    throw new Refused(0, "Could not reach the server; it retries by itself.");
  }
  if (!res.ok) {
    let detail = `The server answered ${res.status}.`;
    try { detail = (await res.json()).detail || detail; } catch { /* not JSON */ }
    if (res.status === 401 || res.status === 403) signOut(detail);
    throw new Refused(res.status, detail);
  }
  return raw ? res : res.json();
}

/** Set text (or an attribute) only when it differs: refreshes touch nothing that is unchanged. */
function setText(el, text) { if (el.textContent !== text) el.textContent = text; }
function setAttr(el, name, value) { if (el.getAttribute(name) !== value) el.setAttribute(name, value); }

// ---- sign in ------------------------------------------------------------------------------

function signOut(message) {
  store?.removeItem(TOKEN_KEY);
  for (const t of state.timers) clearInterval(t);
  state.timers = [];
  $("ins-app").hidden = true;
  $("ins-signin").hidden = false;
  setText($("ins-signin-error"), message || "");
  setText($("ins-status"), "");
}

function wireSignIn() {
  $("ins-token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const value = $("ins-token").value.trim();
    if (!value) return;
    store?.setItem(TOKEN_KEY, value);
    $("ins-token").value = "";
    start();
  });
}

async function start() {
  if (!store?.getItem(TOKEN_KEY)) { signOut(""); return; }
  try {
    await Promise.all([loadRoster(), loadQuizzes()]);
  } catch (e) {
    if (e.status !== 401 && e.status !== 403) setText($("ins-status"), e.message);
    return;
  }
  $("ins-signin").hidden = true;
  $("ins-app").hidden = false;
  fillFilters();
  loadSubmissions();
  loadLive();
  renderJoin();
  state.timers.push(setInterval(() => loadLive().catch(() => {}), LIVE_EVERY_MS));
  state.timers.push(setInterval(() => loadRoster().catch(() => {}), ROSTER_EVERY_MS));
  state.timers.push(setInterval(() => loadQuizzes().catch(() => {}), ROSTER_EVERY_MS * 2));
}

// ---- progress matrix ----------------------------------------------------------------------

function chapterCell(ch, s, labs) {
  const opened = s.chapters_opened.includes(ch.id);
  const parts = [];
  let todo = 0, done = 0, tried = 0;
  if (ch.quiz) {
    todo += 1;
    const q = s.quizzes[ch.quiz];
    if (q) { tried += 1; if (q.first_correct) done += 1;
             parts.push(`quiz: ${q.attempts} attempt${q.attempts === 1 ? "" : "s"}, first ${q.first_correct ? "right" : "wrong"}`); }
    else parts.push("quiz: not tried");
  }
  if (ch.lab) {
    todo += 1;
    const l = s.labs[ch.lab];
    const max = labs.get(ch.lab)?.max_score ?? 0;
    if (l) { tried += 1; if (l.best >= max) done += 1; parts.push(`lab: best ${fmt(l.best)} of ${fmt(max)} (${l.submissions} sent)`); }
    else parts.push("lab: nothing sent");
  }
  for (const sim of ch.sims) {
    const n = s.sim_runs[sim] || 0;
    parts.push(`${sim}: ${n} run${n === 1 ? "" : "s"}`);
  }
  let cls = "cell";
  if (todo && done === todo) cls += " c-done";
  else if (tried) cls += " c-part";
  else if (opened) cls += " c-open";
  const label = `Chapter ${ch.id}, ${opened ? "opened" : "not opened"}${parts.length ? ": " + parts.join("; ") : ""}`;
  return { cls, label, text: todo && (opened || tried) ? `${done}/${todo}` : (opened ? "·" : "") };
}

function renderMatrix() {
  const { chapters, labs, students } = state.roster;
  const labInfo = new Map(labs.map((l) => [l.id, l]));
  const table = $("matrix");
  if (!table.tHead.rows.length) {
    table.tHead.append(h("tr", {}, [h("th", { scope: "col", class: "who" }, "Student"),
      ...chapters.map((c) => h("th", { scope: "col", title: c.title }, String(c.id))),
      h("th", { scope: "col" }, "Quizzes"), h("th", { scope: "col" }, "Labs")]));
  }
  const body = table.tBodies[0];
  const seen = new Set();
  let prev = null;
  for (const s of students) {
    seen.add(s.id);
    let row = state.rows.get(s.id);
    if (!row) {
      const name = h("span", { class: "name" });
      const sub = h("span", { class: "sub" });
      const cells = chapters.map(() => h("td", {}, h("span", { class: "cell" })));
      const quiz = h("td", { class: "num" });
      const lab = h("td", { class: "num" });
      const tr = h("tr", {}, [h("th", { scope: "row", class: "who" }, [name, sub]), ...cells, quiz, lab]);
      row = { tr, name, sub, cells, quiz, lab, search: "" };
      state.rows.set(s.id, row);
    }
    if ((prev ? prev.nextSibling : body.firstChild) !== row.tr) {
      body.insertBefore(row.tr, prev ? prev.nextSibling : body.firstChild);
    }
    prev = row.tr;
    setText(row.name, s.name);
    setText(row.sub, s.email || (s.roster && !s.joined ? "not joined yet" : ""));
    row.search = `${s.name} ${s.email || ""}`.toLowerCase();
    chapters.forEach((ch, i) => {
      const c = chapterCell(ch, s, labInfo);
      const span = row.cells[i].firstChild;
      setAttr(span, "class", c.cls);
      setAttr(span, "title", c.label);
      setAttr(span, "aria-label", c.label);
      setText(span, c.text);
    });
    const qs = Object.values(s.quizzes);
    setText(row.quiz, `${qs.filter((q) => q.first_correct).length}/${chapters.filter((c) => c.quiz).length}`);
    const total = Object.values(s.labs).reduce((a, l) => a + l.best, 0);
    const max = labs.reduce((a, l) => a + l.max_score, 0);
    setText(row.lab, `${fmt(total)}/${fmt(max)}`);
  }
  for (const [id, row] of state.rows) {
    if (!seen.has(id)) { row.tr.remove(); state.rows.delete(id); }
  }
  applyFilter();
  const joined = students.filter((s) => s.joined).length;
  setText($("progress-summary"), `${students.length} student${students.length === 1 ? "" : "s"}` +
    (joined !== students.length ? ` · ${joined} joined` : ""));
}

function applyFilter() {
  const q = $("progress-filter").value.trim().toLowerCase();
  for (const row of state.rows.values()) {
    const hide = Boolean(q) && !row.search.includes(q);
    if (row.tr.hidden !== hide) row.tr.hidden = hide;
  }
}

async function loadRoster() {
  state.roster = await api("/api/instructor/students");
  renderMatrix();
  renderLabs();
  setText($("ins-status"), `Updated ${new Date().toLocaleTimeString()}`);
}

// ---- live panel -----------------------------------------------------------------------------

async function loadLive() {
  const live = await api("/api/instructor/live");
  setText($("live-summary"), `${live.connected} student${live.connected === 1 ? "" : "s"} connected · ` +
    `${live.sessions} simulation${live.sessions === 1 ? "" : "s"} open` + (live.anonymous ? ` (${live.anonymous} without a name)` : ""));
  const grid = $("live-chapters");
  for (const c of live.chapters) {
    let tile = state.liveTiles.get(c.chapter);
    if (!tile) {
      const count = h("span", { class: "live-count" });
      const detail = h("span", { class: "live-detail" });
      const el = h("div", { class: "live-tile" }, [h("span", { class: "live-ch" }, `Ch. ${c.chapter}`), count, detail]);
      el.title = c.title;
      grid.append(el);
      tile = { el, count, detail };
      state.liveTiles.set(c.chapter, tile);
    }
    setText(tile.count, String(c.students));
    const sims = Object.entries(c.sims).map(([k, v]) => `${k} ${v}`).join(", ");
    setText(tile.detail, c.sessions ? `${c.running} running · ${sims}` : "—");
    tile.el.classList.toggle("active", c.sessions > 0);
  }
  const list = $("live-students");
  const seen = new Set();
  for (const s of live.students) {
    seen.add(s.id);
    let item = state.liveItems.get(s.id);
    if (!item) {
      const name = h("span", { class: "name" });
      const what = h("span", { class: "what" });
      item = { li: h("li", {}, [name, what]), name, what };
      state.liveItems.set(s.id, item);
    }
    // keep the server's (alphabetical) order, moving a node only when it is out of place
    const at = list.children[seen.size - 1];
    if (at !== item.li) list.insertBefore(item.li, at || null);
    setText(item.name, s.name);
    setText(item.what, s.sessions.map((x) => `${x.sim}${x.running ? " ▶" : ""}`).join(" · "));
  }
  for (const [id, item] of state.liveItems) {
    if (!seen.has(id)) { item.li.remove(); state.liveItems.delete(id); }
  }
  if (!live.students.length && !list.querySelector(".empty")) list.append(h("li", { class: "empty" }, "Nobody has a simulation open."));
  if (live.students.length) list.querySelector(".empty")?.remove();
}

// ---- quiz item analysis -------------------------------------------------------------------

async function loadQuizzes() {
  state.quizzes = await api("/api/instructor/quizzes");
  const box = $("quiz-items");
  box.replaceChildren(...state.quizzes.map((q) => h("article", { class: "quiz-item" }, [
    h("h3", {}, [h("span", { class: "kicker" }, `Chapter ${q.chapter} · ${q.first_attempts} first attempt${q.first_attempts === 1 ? "" : "s"}`), h("span", {}, q.question)]),
    h("ol", { class: "bars" }, q.choices.map((text, i) => {
      const pct = Math.round(q.shares[i] * 100);
      const bar = h("span", { class: "bar-fill" });
      bar.style.width = `${pct}%`;
      return h("li", { class: i === q.answer ? "key" : "" }, [
        h("span", { class: "bar-label" }, [i === q.answer ? h("span", { class: "tick", "aria-label": "the key" }, "✓ ") : null, text]),
        h("span", { class: "bar" }, bar),
        h("span", { class: "bar-num" }, `${pct}% (${q.counts[i]})`),
      ]);
    })),
  ])));
}

// ---- labs: histograms and regrade ---------------------------------------------------------

const BINS = 10;

function renderLabs() {
  const box = $("lab-hists");
  const { labs, students } = state.roster;
  for (const lab of labs) {
    let card = box.querySelector(`[data-lab="${CSS.escape(lab.id)}"]`);
    if (!card) {
      const bars = h("div", { class: "hist", role: "img" });
      for (let i = 0; i < BINS; i++) bars.append(h("span", { class: "hist-bar" }, h("span", { class: "hist-fill" })));
      const button = h("button", { type: "button" }, "Regrade all submissions");
      const progress = h("progress", { max: "1", value: "0", hidden: true });
      const note = h("p", { class: "ins-note regrade-note", "aria-live": "polite" });
      card = h("article", { class: "lab-card", "data-lab": lab.id }, [
        h("h3", {}, [h("span", { class: "kicker" }, `Chapter ${lab.chapter} · ${fmt(lab.max_score)} points`), h("span", {}, lab.title)]),
        h("p", { class: "ins-note lab-stats" }), bars,
        h("div", { class: "hist-axis" }, [h("span", {}, "0"), h("span", {}, fmt(lab.max_score))]),
        h("div", { class: "ins-row" }, [button, progress]), note]);
      button.addEventListener("click", () => regrade(lab, button, progress, note));
      box.append(card);
    }
    const best = students.map((s) => s.labs[lab.id]?.best).filter((b) => b !== undefined);
    const counts = new Array(BINS).fill(0);
    for (const b of best) counts[Math.min(BINS - 1, Math.floor((b / (lab.max_score || 1)) * BINS))] += 1;
    const top = Math.max(1, ...counts);
    const bars = card.querySelectorAll(".hist-fill");
    counts.forEach((n, i) => {
      const height = `${Math.round((n / top) * 100)}%`;
      if (bars[i].style.height !== height) bars[i].style.height = height;
      setAttr(bars[i].parentElement, "title", `${n} student${n === 1 ? "" : "s"} scored ${fmt((i / BINS) * lab.max_score)}–${fmt(((i + 1) / BINS) * lab.max_score)}`);
    });
    const mean = best.length ? best.reduce((a, b) => a + b, 0) / best.length : 0;
    setText(card.querySelector(".lab-stats"), best.length
      ? `${best.length} submitted · mean best ${fmt(mean)} · ${best.filter((b) => b >= lab.max_score).length} full marks`
      : "Nobody has submitted yet.");
    setAttr(card.querySelector(".hist"), "aria-label", `Histogram of best scores: ${counts.join(", ")}`);
  }
}

async function regrade(lab, button, progress, note) {
  button.disabled = true;
  setText(note, "Starting…");
  let job;
  try {
    job = await api(`/api/instructor/labs/${encodeURIComponent(lab.id)}/regrade`, { method: "POST" });
  } catch (e) {
    setText(note, e.message); button.disabled = false; return;
  }
  progress.hidden = false;
  while (job.state === "running") {
    progress.max = Math.max(1, job.total);
    progress.value = job.done;
    setText(note, `Regrading ${job.done} of ${job.total || "…"}`);
    await new Promise((r) => setTimeout(r, 500));
    try { job = await api(`/api/instructor/regrades/${job.id}`); } catch (e) { setText(note, e.message); break; }
  }
  progress.value = progress.max;
  button.disabled = false;
  if (job.state === "done") {
    setText(note, `Done: ${job.total} regraded · ${job.changed} score${job.changed === 1 ? "" : "s"} changed ` +
      `(${job.up} up, ${job.down} down)` + (job.failed ? ` · ${job.failed} could not be regraded and kept their score` : ""));
  } else if (job.state === "failed") {
    setText(note, `The regrade stopped: ${job.error}`);
  }
  loadRoster().catch(() => {});
  loadSubmissions();
}

// ---- submissions ----------------------------------------------------------------------------

function fillFilters() {
  const labSel = $("subs-lab");
  if (labSel.options.length === 1) {
    for (const l of state.roster.labs) labSel.append(h("option", { value: l.id }, l.title));
  }
  const stSel = $("subs-student");
  const keep = stSel.value;
  stSel.replaceChildren(h("option", { value: "" }, "Everyone"),
    ...[...state.roster.students].sort((a, b) => a.name.localeCompare(b.name))
      .map((s) => h("option", { value: s.id }, s.email ? `${s.name} (${s.email})` : s.name)));
  stSel.value = keep;
  const reload = () => { state.subsOffset = 0; loadSubmissions(); };
  labSel.onchange = reload;
  stSel.onchange = reload;
  $("subs-prev").onclick = () => { state.subsOffset = Math.max(0, state.subsOffset - PAGE_SIZE); loadSubmissions(); };
  $("subs-next").onclick = () => { state.subsOffset += PAGE_SIZE; loadSubmissions(); };
}

async function loadSubmissions() {
  const params = new URLSearchParams({ limit: String(PAGE_SIZE), offset: String(state.subsOffset) });
  if ($("subs-lab").value) params.set("lab_id", $("subs-lab").value);
  if ($("subs-student").value) params.set("student_id", $("subs-student").value);
  let page;
  try { page = await api(`/api/instructor/submissions?${params}`); } catch (e) { setText($("subs-summary"), e.message); return; }
  state.subsTotal = page.total;
  const list = $("subs-list");
  list.replaceChildren(...page.items.map((s) => {
    const b = h("button", { type: "button", class: "sub-item" }, [
      h("span", { class: "name" }, s.student_name),
      h("span", { class: `score s-${s.status}` }, `${fmt(s.score)}/${fmt(s.max_score)}`),
      h("span", { class: "meta" }, `${s.lab_id} · ${new Date(s.created_at).toLocaleString()}${s.regraded_at ? " · regraded" : ""}`)]);
    b.addEventListener("click", () => { for (const x of list.querySelectorAll(".sub-item")) x.classList.remove("on"); b.classList.add("on"); showSubmission(s); });
    return h("li", {}, b);
  }));
  if (!page.items.length) list.append(h("li", { class: "ins-note" }, "No submissions match."));
  const last = Math.min(page.total, state.subsOffset + page.items.length);
  setText($("subs-page"), page.total ? `${state.subsOffset + 1}–${last} of ${page.total}` : "");
  setText($("subs-summary"), `${page.total} submission${page.total === 1 ? "" : "s"}`);
  $("subs-prev").disabled = state.subsOffset === 0;
  $("subs-next").disabled = last >= page.total;
}

function showSubmission(s) {
  $("subs-detail").replaceChildren(...[
    h("h3", {}, [h("span", {}, s.student_name), h("span", { class: "ins-note" }, ` · ${s.lab_id} · ${s.status} · ${fmt(s.score)} of ${fmt(s.max_score)}`)]),
    s.message ? h("p", { class: "ins-note" }, s.message) : null,
    h("ul", { class: "tests" }, s.tests.map((t) => h("li", { class: t.score >= t.max_score ? "pass" : "fail" }, [
      h("span", { class: "t-name" }, `${t.name} — ${fmt(t.score)}/${fmt(t.max_score)}`),
      h("span", { class: "t-out" }, t.output)]))),
    h("pre", { class: "code" }, h("code", {}, s.code))].filter(Boolean));
}

// ---- gradebook and join code ------------------------------------------------------------------

async function download(format, name) {
  setText($("gb-error"), "");
  try {
    const res = await api(`/api/instructor/gradebook.csv${format ? "?format=" + format : ""}`, { raw: true });
    const url = URL.createObjectURL(await res.blob());
    const a = h("a", { href: url, download: name });
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (e) {
    setText($("gb-error"), e.message);
  }
}

function renderJoin() {
  const code = state.roster.join_code;
  $("ins-join").replaceChildren(code
    ? h("p", {}, ["Class join code: ", h("strong", { class: "code-inline" }, code),
                  " · students open ", h("code", {}, `${location.origin}/?join=${code}`)])
    : h("p", { class: "ins-note" }, "Self-study mode: anyone may register (start the server with --class-mode for a join code)."));
}

function fmt(x) {
  return Number.isInteger(x) ? String(x) : Number(x).toFixed(Math.abs(x) < 10 ? 2 : 1).replace(/\.?0+$/, "");
}

wireSignIn();
$("progress-filter").addEventListener("input", applyFilter);
$("gb-plain").addEventListener("click", () => download("", "gradebook.csv"));
$("gb-canvas").addEventListener("click", () => download("canvas", "gradebook-canvas.csv"));
start();
