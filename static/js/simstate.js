// A sim widget's state and its transitions, with no DOM, no socket and no timers: every
// function takes the widget's state table `ui`, updates it, and returns the protocol v1
// messages to send (an array, often empty). simwidget.js sends them and repaints.
//
// Everything the server knows comes from the sim's manifest (`ready.manifest`, the same as
// GET /api/sims): the params, the command buttons and which of them return a new state,
// evaluate's label, heading and arguments, the display labels. Nothing here restates it.

import { ConnState as Conn } from "./socket.js";

/** Connection states (socket.js owns them). */
export { Conn };

/** Protocol facts this module relies on (checked against server/protocol.py by the tests). */
export const EPISODE_OVER = "episode_over";
export const TRAINING = "training";
/** Error codes that answer a pending command. */
export const COMMAND_ERRORS = ["bad_params", "unknown_command", "busy"];

const MAX_FRAMES = 400;          // recent states kept for trails (view.frames)
const DEFAULT_FPS = 30;

const defaultsOf = (schema) =>
  Object.fromEntries(Object.entries(schema || {}).map(([k, p]) => [k, p.default]));

/** "crash_rate" → "Crash rate"; an id the sim labels gets its label. */
export function humanize(key, labels = {}) {
  if (labels && Object.prototype.hasOwnProperty.call(labels, key)) return labels[key];
  const s = String(key).replace(/[_.]+/g, " ").trim();
  return s.charAt(0).toUpperCase() + s.slice(1);
}

/** The command buttons a manifest declares (every command but evaluate), in order. */
export function commandButtons(manifest) {
  return Object.entries(manifest?.commands || {})
    .filter(([name]) => name !== "evaluate")
    .map(([name, c]) => ({ name, label: c.label, help: c.help || "", returnsState: !!c.returns_state }));
}

/** The widget's whole UI state: one table, updated by the transitions below. */
export function initialState(manifest, module = {}) {
  return {
    sim: manifest.id,
    title: manifest.title || humanize(manifest.id),
    manifest,
    conn: Conn.CONNECTING,
    phase: "loading",        // loading | training | idle | running | done
    everReady: false,
    params: defaultsOf(manifest.params),
    unsent: {},              // param changes not sent yet (sliders are throttled)
    sent: {},                // param values the running episode already has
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

export const labels = (ui) => ui.manifest.labels || {};
export const returnsState = (ui, name) => !!ui.manifest.commands?.[name]?.returns_state;

function say(ui, message = "", kind = "info") { ui.message = message; ui.messageKind = kind; }

// ---- what the student does ----------------------------------------------------------------

/** A param moved: remember it; `flushSet` sends what changed. */
export function queueSet(ui, name, value) {
  ui.params[name] = value;
  ui.unsent[name] = value;
}

/** The param changes the episode does not have yet, as one `set` (or nothing). */
export function flushSet(ui) {
  const changes = Object.fromEntries(Object.entries(ui.unsent).filter(([k, v]) => ui.sent[k] !== v));
  ui.unsent = {};
  if (!ui.everReady || !Object.keys(changes).length) return [];
  Object.assign(ui.sent, changes);
  return [{ type: "set", params: changes }];
}

function startEpisode(ui) {
  ui.unsent = {};
  ui.sent = { ...ui.params };
  ui.phase = "idle";
  ui.summary = null;
  ui.frames = [];
  ui.step = 0;
  return [{ type: "reset", params: { ...ui.params } }];
}

export function toggleRun(ui) {
  if (!ui.everReady) return [];
  say(ui);
  if (ui.phase === "running") {
    ui.phase = "idle";
    return [{ type: "pause" }];
  }
  const out = ui.phase === "done" ? startEpisode(ui) : [];
  out.push(...flushSet(ui), { type: "run", fps: ui.fps });
  ui.phase = "running";
  return out;
}

export function step(ui) {
  if (!ui.everReady) return [];
  say(ui);
  const out = ui.phase === "done" ? startEpisode(ui) : [];
  out.push(...flushSet(ui), { type: "step" });
  ui.phase = "idle";
  return out;
}

export function reset(ui) {
  if (!ui.everReady) return [];
  say(ui);
  return startEpisode(ui);
}

export function command(ui, name, args = {}) {
  if (!ui.everReady || ui.pending) return [];
  say(ui);
  const out = flushSet(ui);
  ui.pending = name;
  if (returnsState(ui, name) && ui.phase === "running") ui.phase = "idle";
  out.push({ type: "command", name, args });
  return out;
}

/** Evaluate at the current params with evaluate's declared defaults. */
export function evaluate(ui) {
  if (!ui.everReady || ui.pending) return [];
  const args = { ...ui.params, ...defaultsOf(ui.manifest.evaluate?.args) };
  ui.evalArgs = args;
  ui.evalProgress = { done: 0, total: 1 };
  return command(ui, "evaluate", args);
}

// ---- what the server says -------------------------------------------------------------------

export function connection(ui, conn, info = {}) {
  ui.conn = conn;
  if (conn === Conn.RECONNECTING && ui.everReady) {
    say(ui, "The connection dropped; reconnecting…", "error");
    if (ui.phase === "running") ui.phase = "idle";
  } else if (conn === Conn.CLOSED && info.final && ui.everReady) {
    say(ui, "The server closed the connection. Reload the page to start again.", "error");
    ui.phase = "idle";
  }
  return [];
}

export function ready(ui, m) {
  const reconnect = ui.everReady;
  ui.everReady = true;
  if (m.manifest) ui.manifest = m.manifest;
  ui.scene = m.scene || {};
  ui.training = null;
  // keep anything the student moved while the models were training
  if (!reconnect) ui.params = { ...m.params, ...ui.unsent };
  // the server starts an episode without a frame; ask for one with the current params
  const out = startEpisode(ui);
  say(ui, reconnect ? "Reconnected; the episode was restarted." : "");
  return out;
}

/**
 * The state a `frame` message stands for (server.protocol.apply_frame): a full frame carries
 * it whole; a delta frame carries the keys that `changes` and the items `append`ed to lists.
 */
export function applyFrame(prev, m) {
  if (m.state) return m.state;
  if (!prev) return null;
  const state = { ...prev, ...(m.changes || {}) };
  for (const [key, items] of Object.entries(m.append || {})) state[key] = prev[key].concat(items);
  return state;
}

export function frame(ui, m) {
  const state = applyFrame(ui.state, m);
  if (!state) return [];   // a delta with nothing to apply it to: wait for a full frame
  if (m.step === 0 || m.step < ui.step) ui.frames = [];
  ui.state = state;
  ui.step = m.step;
  ui.frames.push(state);
  if (ui.frames.length > MAX_FRAMES) ui.frames.splice(0, ui.frames.length - MAX_FRAMES);
  if (m.step === 0 && ui.phase === "done") ui.phase = "idle";
  return [];
}

export function done(ui, m) {
  ui.summary = m.summary;
  ui.phase = "done";
  return [];
}

export function progress(ui, m) {
  ui.progress = m;
  if (m.kind === TRAINING || !ui.everReady) {
    ui.training = m;
    ui.phase = "training";
  } else if (ui.pending === "evaluate" && (m.command ?? "evaluate") === "evaluate") {
    ui.evalProgress = { done: m.done, total: m.total };
  }
  return [];
}

export function result(ui, m) {
  ui.results = { ...ui.results, [m.name]: m.data };
  if (m.name === "evaluate") {
    ui.evalData = m.data;
    ui.evalProgress = null;
  }
  if (ui.pending === m.name) ui.pending = null;
  // a state command that asks to be played (the manifest's then_run): run from its new frame
  if (ui.manifest.commands?.[m.name]?.then_run && ui.phase !== "running") {
    ui.phase = "running";
    return [{ type: "run", fps: ui.fps }];
  }
  return [];
}

export function error(ui, m) {
  // an error while a command is pending is that command's answer (busy, bad args, failure)
  if (ui.pending && COMMAND_ERRORS.includes(m.code)) {
    if (ui.pending === "evaluate") ui.evalProgress = null;
    ui.pending = null;
  }
  if (m.code === "busy" && !ui.everReady) return [];   // training: the overlay already says so
  if (m.code === EPISODE_OVER) ui.phase = "done";
  say(ui, m.message || `The server refused that (${m.code}).`, "error");
  return [];
}

/** What the sim module's draw(), status() and evaluateTable() get to read. */
export function view(ui, width, height) {
  return {
    width, height, scene: ui.scene, state: ui.state, frames: ui.frames, params: ui.params,
    results: ui.results, progress: ui.progress, summary: ui.summary, step: ui.step,
    phase: ui.phase, labels: labels(ui),
  };
}

/** The status line: [announced text, per-frame detail, kind]. */
export function statusText(ui) {
  if (ui.message) return [ui.message, ui.messageKind];
  if (!ui.everReady) {
    return [ui.phase === "training" ? "Training the policies — the simulation starts when they are ready."
                                    : "Connecting to the simulation…", "info"];
  }
  let text = {
    running: "Running",
    idle: ui.step ? "Paused" : "Ready — press Run",
    done: "Episode over — Run starts a new one",
  }[ui.phase] || "";
  if (ui.pending && ui.pending !== "evaluate") {
    text += ` · ${ui.manifest.commands?.[ui.pending]?.label || humanize(ui.pending)}…`;
  }
  return [text, "info"];
}

/** "At the current settings: …" under the evaluate heading. */
export function describeArgs(ui, args) {
  const schema = { ...(ui.manifest.params || {}), ...(ui.manifest.evaluate?.args || {}) };
  const parts = Object.entries(args || {})
    .filter(([k]) => schema[k] && schema[k].type !== "choice" && !(k in (ui.manifest.evaluate?.args || {})))
    .map(([k, v]) => `${schema[k].label || humanize(k)} ${typeof v === "number" ? +v.toPrecision(4) : v}`);
  // "every method" only where the sim names more than one (GAIL trains one policy)
  const same = Object.keys(ui.manifest.labels || {}).length > 1 ? "Every method, same seeds."
                                                                  : "Seeded: the same settings give the same numbers.";
  return parts.length ? `At the current settings: ${parts.join(", ")}. ${same}` : same;
}
