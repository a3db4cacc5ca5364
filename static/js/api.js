// The REST client: JSON in and out, the student's Bearer token from localStorage, and the
// student's identity (created on first need; a personal link's ?token= is adopted).

const TOKEN_KEY = "lecture.token";
const NAME_KEY = "lecture.name";
export const DEFAULT_NAME = "Student";

/** An HTTP error: `.status` is the code, `.detail` the server's explanation. */
export class ApiError extends Error {
  constructor(status, detail) {
    super(detail || `HTTP ${status}`);
    this.name = "ApiError";
    this.status = status;
    this.detail = detail;
  }
}

function storage() {
  try { return window.localStorage; } catch { return null; }
}

export function token() {
  return storage()?.getItem(TOKEN_KEY) || null;
}

export function storedName() {
  return storage()?.getItem(NAME_KEY) || null;
}

function remember(student) {
  const s = storage();
  if (!s) return;
  if (student.token) s.setItem(TOKEN_KEY, student.token);
  if (student.name) s.setItem(NAME_KEY, student.name);
}

function forget() {
  storage()?.removeItem(TOKEN_KEY);
}

// A personal link (class mode) carries ?token=…: keep it, then drop it from the address bar.
(function adoptTokenFromUrl() {
  const url = new URL(window.location.href);
  const t = url.searchParams.get("token");
  if (!t) return;
  storage()?.setItem(TOKEN_KEY, t);
  url.searchParams.delete("token");
  window.history.replaceState(null, "", url.pathname + url.search + url.hash);
})();

// A join link (/?join=<code>: the class code, or a student's personal roster code) is kept for
// the tab, so a student who goes on to a chapter before saving a name still registers with it.
// A code different from the one this browser last claimed signs in again: a personal link
// always opens as its own student, even in a browser that already holds another token.
const JOIN_KEY = "lecture.join";
const CLAIMED_KEY = "lecture.joined";

function session() {
  try { return window.sessionStorage; } catch { return null; }
}

(function keepJoinCode() {
  const code = new URL(window.location.href).searchParams.get("join");
  if (!code) return;
  session()?.setItem(JOIN_KEY, code);
  if (storage()?.getItem(CLAIMED_KEY) !== code) storage()?.removeItem(TOKEN_KEY);
})();

function joinCode() {
  return new URL(window.location.href).searchParams.get("join") || session()?.getItem(JOIN_KEY) || null;
}

function detailOf(body, status) {
  if (body && typeof body.detail === "string") return body.detail;
  if (body && Array.isArray(body.detail)) {
    // FastAPI's 422: a list of {loc, msg}
    return body.detail.map((d) => (d.loc ? `${d.loc.slice(1).join(".")}: ` : "") + d.msg).join("; ");
  }
  return `The server answered ${status}.`;
}

async function request(path, { method = "GET", body, auth = true, headers = {} } = {}) {
  const h = { Accept: "application/json", ...headers };
  const t = auth ? token() : null;
  if (t) h.Authorization = `Bearer ${t}`;
  let payload;
  if (body !== undefined) {
    h["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  let res;
  try {
    res = await fetch(path, { method, headers: h, body: payload });
  } catch (e) {
    throw new ApiError(0, "Could not reach the server. Check your connection and try again.");
  }
  const text = await res.text();
  let data = null;
  if (text) {
    try { data = JSON.parse(text); } catch { data = text; }
  }
  if (!res.ok) throw new ApiError(res.status, detailOf(data, res.status));
  return data;
}

let creating = null;

/** Make sure this browser has a student; resolves to the stored token. */
export async function ensureStudent(name) {
  const t = token();
  if (t) return t;
  if (!creating) {
    const join = joinCode();
    const body = { name: (name || storedName() || DEFAULT_NAME).slice(0, 80) };
    if (join) body.join_code = join;
    creating = request("/api/students", { method: "POST", body, auth: false })
      .then((student) => {
        remember(student);
        if (join) storage()?.setItem(CLAIMED_KEY, join);
        notify();
        return student.token;
      })
      .finally(() => { creating = null; });
  }
  return creating;
}

/**
 * fetchJSON(path, {method, body}) → parsed JSON; throws ApiError on HTTP errors.
 * Adds the Bearer token; with `student: true` it creates the student first. A stale token
 * (401, e.g. the server's database was reset) is replaced by a fresh student once.
 */
export async function fetchJSON(path, opts = {}) {
  if (opts.student) await ensureStudent();
  try {
    return await request(path, opts);
  } catch (e) {
    if (e instanceof ApiError && e.status === 401 && token() && opts.auth !== false && !opts._retried) {
      forget();
      await ensureStudent();
      return fetchJSON(path, { ...opts, _retried: true });
    }
    throw e;
  }
}

/** The student's identity and progress, or null when this browser has none yet. */
export async function me() {
  if (!token()) return null;
  try {
    return await fetchJSON("/api/me");
  } catch (e) {
    if (e instanceof ApiError && (e.status === 401 || e.status === 404)) return null;
    throw e;
  }
}

/** Rename the student (needs PATCH /api/me on the server). */
export async function rename(name) {
  const student = await fetchJSON("/api/me", { method: "PATCH", body: { name }, student: true });
  remember({ name: student.name || name });
  notify();
  return student;
}

// ---- identity changes: the top bar and pages listen ----------------------------------------

const listeners = new Set();
export function onIdentity(fn) { listeners.add(fn); return () => listeners.delete(fn); }
function notify() { for (const fn of listeners) fn(); }

/** The object handed to widgets written by other modules (labs). */
export const api = { fetchJSON, ensureStudent, me, token, ApiError };
export default api;
