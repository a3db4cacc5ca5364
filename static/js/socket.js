// The one module that owns a simulation's WebSocket (protocol v1, server/protocol.py):
// connect with the student's token, reconnect with backoff, queue sends while connecting,
// and dispatch each server message to the handler registered for its `type`.

import { token } from "./api.js";

/** Message types this client sends and handles; tests check them against server.protocol. */
export const CLIENT_TYPES = ["reset", "run", "pause", "step", "set", "command"];
export const SERVER_TYPES = ["ready", "frame", "done", "progress", "result", "error"];

/** Connection states, as shown by the widget's connection dot. */
export const ConnState = Object.freeze({
  CONNECTING: "connecting",
  OPEN: "open",
  RECONNECTING: "reconnecting",
  CLOSED: "closed",
});

const MIN_BACKOFF_MS = 500;
const MAX_BACKOFF_MS = 10000;
const MAX_QUEUE = 64;
// close codes after which trying again will not help (policy, unknown sim); a 1008 for
// flooding is treated the same way so a runaway client does not hammer the server
const FINAL_CLOSE_CODES = new Set([1003, 1008, 4003, 4004, 4401, 4403, 4404]);

/** Frame encodings (server.protocol.FRAME_ENCODINGS); this client applies deltas. */
export const FRAME_ENCODINGS = ["full", "delta"];

export function socketURL(simId, frames = "delta") {
  const scheme = window.location.protocol === "https:" ? "wss" : "ws";
  const t = token();
  const query = new URLSearchParams();
  if (t) query.set("token", t);
  if (frames !== "full") query.set("frames", frames);
  const q = query.toString() ? `?${query}` : "";
  return `${scheme}://${window.location.host}/ws/sims/${encodeURIComponent(simId)}${q}`;
}

/** The page may ask for whole frames with `?frames=full` (to compare the two encodings). */
function frameEncoding() {
  const asked = new URLSearchParams(window.location.search).get("frames");
  return FRAME_ENCODINGS.includes(asked) ? asked : "delta";
}

export class SimSocket {
  /**
   * @param {string} simId
   * @param {{onState?: (state: string, info: object) => void}} [opts]
   */
  constructor(simId, { onState = () => {}, frames = frameEncoding() } = {}) {
    this.simId = simId;
    this.frames = frames;
    this.onState = onState;
    this.handlers = new Map();
    this.queue = [];
    this.ws = null;
    this.state = ConnState.CLOSED;
    this.attempts = 0;
    this.timer = null;
    this.wanted = false;
  }

  /** Register `fn(msg)` for server messages of `type` (one of SERVER_TYPES). */
  on(type, fn) {
    if (!SERVER_TYPES.includes(type)) throw new Error(`unknown server message type ${type}`);
    this.handlers.set(type, fn);
    return this;
  }

  connect() {
    this.wanted = true;
    if (this.ws && this.ws.readyState <= WebSocket.OPEN) return;
    clearTimeout(this.timer);
    this._setState(this.attempts ? ConnState.RECONNECTING : ConnState.CONNECTING);
    let ws;
    try {
      ws = new WebSocket(socketURL(this.simId, this.frames));
    } catch (e) {
      this._scheduleReconnect({ code: 0, reason: String(e) });
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.attempts = 0;
      this._setState(ConnState.OPEN);
      const pending = this.queue.splice(0);
      for (const text of pending) ws.send(text);
    };
    ws.onmessage = (ev) => this._dispatch(ev.data);
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      if (!this.wanted) { this._setState(ConnState.CLOSED, { code: ev.code }); return; }
      if (FINAL_CLOSE_CODES.has(ev.code)) {
        this.wanted = false;
        this._setState(ConnState.CLOSED, { code: ev.code, reason: ev.reason, final: true });
        return;
      }
      this._scheduleReconnect(ev);
    };
    // onerror is always followed by onclose, which decides what to do
    ws.onerror = () => {};
  }

  /** Send one client message; queued (bounded) while the socket is connecting. */
  send(msg) {
    if (!CLIENT_TYPES.includes(msg.type)) throw new Error(`unknown client message type ${msg.type}`);
    const text = JSON.stringify(msg);
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(text);
      return;
    }
    if (this.queue.length >= MAX_QUEUE) this.queue.shift();
    this.queue.push(text);
    if (!this.ws && this.wanted && !this.timer) this.connect();
  }

  // the protocol's client messages, by name
  reset(params, seed) {
    const msg = { type: "reset" };
    if (params) msg.params = params;
    if (seed !== undefined && seed !== null) msg.seed = seed;
    this.send(msg);
  }
  run(fps) { this.send(fps === undefined ? { type: "run" } : { type: "run", fps }); }
  pause() { this.send({ type: "pause" }); }
  step() { this.send({ type: "step" }); }
  set(params) { this.send({ type: "set", params }); }
  command(name, args = {}) { this.send({ type: "command", name, args }); }

  /** Drop any queued messages (e.g. a stale reset before the reconnect's own). */
  clearQueue() { this.queue.length = 0; }

  close() {
    this.wanted = false;
    clearTimeout(this.timer);
    this.timer = null;
    this.queue.length = 0;
    if (this.ws) this.ws.close(1000);
    this.ws = null;
    this._setState(ConnState.CLOSED);
  }

  _scheduleReconnect(ev) {
    this.attempts += 1;
    const base = Math.min(MAX_BACKOFF_MS, MIN_BACKOFF_MS * 2 ** (this.attempts - 1));
    const delay = base / 2 + Math.random() * base / 2;   // jitter: don't reconnect in lockstep
    this._setState(ConnState.RECONNECTING, { code: ev.code, delay, attempts: this.attempts });
    clearTimeout(this.timer);
    this.timer = setTimeout(() => { this.timer = null; this.connect(); }, delay);
  }

  _dispatch(text) {
    let msg;
    try {
      msg = JSON.parse(text);
    } catch {
      console.warn(`sim ${this.simId}: a message that is not JSON was ignored`);
      return;
    }
    const handler = this.handlers.get(msg && msg.type);
    if (handler) handler(msg);
  }

  _setState(state, info = {}) {
    this.state = state;
    this.onState(state, info);
  }
}
