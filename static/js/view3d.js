// The "View in 3-D" control of the bench and wind widgets (SPEC §9). It asks the widget's own
// sim socket for `view3d`; the answer is a private address under /viser/ that shows this
// student's run in 3-D — the same session, so params, seed, method and pause stay in step.
// The scene opens in the page (a same-origin frame under the widget) or in a new tab. When
// the server runs without Viser (`lecture serve --no-viser`) the control says why instead.
//
// Wiring (the widget owns the socket and routes the command's answer here):
//   const v3d = offers3D(manifest) ? mountView3D(container, { send: (m) => socket.send(m) }) : null;
//   on `result` named "view3d": v3d.onResult(msg.data);  on an error answering it: v3d.onError(msg.message)

import { h } from "./dom.js";

export const COMMAND = "view3d";

/** True when a sim's manifest offers the 3-D view (the server registers it on bench and wind). */
export function offers3D(manifest) {
  return !!manifest?.commands?.[COMMAND];
}

let statusPromise = null;

/** `{available, reason, sims}` from GET /api/view3d, fetched once per page. */
export function view3dStatus() {
  if (!statusPromise) {
    statusPromise = fetch("/api/view3d", { headers: { Accept: "application/json" } })
      .then((r) => (r.ok ? r.json() : { available: false, reason: "The 3-D view is not offered here." }))
      .catch(() => ({ available: false, reason: "Could not reach the server to ask about the 3-D view." }));
  }
  return statusPromise;
}

export class View3D {
  /**
   * @param {HTMLElement} host  where the control (and the in-page scene) goes
   * @param {{send: (msg: object) => void}} opts  sends a protocol message on the sim's socket
   */
  constructor(host, { send }) {
    this.send = send;
    this.pending = false;
    this.tab = null;
    this.button = h("button", { type: "button", class: "view3d-open" }, "View in 3-D");
    this.newTab = h("input", { type: "checkbox", class: "view3d-newtab" });
    this.note = h("p", { class: "widget-note view3d-note", role: "status", "aria-live": "polite" });
    this.frameBox = h("div", { class: "view3d-frame" });
    this.element = h("div", { class: "view3d", "data-state": "idle" }, [
      h("div", { class: "view3d-row" }, [
        this.button,
        h("label", { class: "view3d-tab-label" }, [this.newTab, " in a new tab"]),
      ]),
      this.note,
      this.frameBox,
    ]);
    this.button.addEventListener("click", () => this.ask());
    host.appendChild(this.element);
    view3dStatus().then((s) => { if (!s.available) this.absent(s.reason); });
  }

  /** No 3-D view on this server: keep the control, disabled, with the reason beside it. */
  absent(reason) {
    this.button.disabled = true;
    this.newTab.disabled = true;
    this.element.dataset.state = "absent";
    this.say(reason || "The 3-D view is off on this server.");
  }

  say(text) {
    this.note.textContent = text || "";
  }

  ask() {
    if (this.pending || this.button.disabled) return;
    this.pending = true;
    this.element.dataset.state = "asking";
    // A tab opened later, when the answer arrives, would count as a pop-up: open it now.
    this.tab = this.newTab.checked ? window.open("", "_blank") : null;
    this.say("Opening the 3-D view…");
    this.send({ type: "command", name: COMMAND });
  }

  /** The `result` of `view3d`: `{url}`, this session's private 3-D address. */
  onResult(data) {
    this.pending = false;
    const url = data?.url;
    if (!url || !url.startsWith("/viser/")) { this.onError("The server sent no 3-D address."); return; }
    if (this.tab && !this.tab.closed) {
      this.tab.opener = null;
      this.tab.location.href = url;
      this.tab = null;
      this.element.dataset.state = "tab";
      this.say("The 3-D view is open in another tab. It follows this simulation: Run, Pause and the controls here drive both.");
      return;
    }
    this.showInPage(url);
  }

  /** An `error` answering `view3d` (e.g. the server runs with --no-viser): say why. */
  onError(message) {
    this.pending = false;
    if (this.tab && !this.tab.closed) this.tab.close();
    this.tab = null;
    this.element.dataset.state = "error";
    this.say(message);
    if (/--no-viser|unavailable|off on this server/.test(message || "")) this.absent(message);
  }

  showInPage(url) {
    const frame = h("iframe", {
      src: url, title: "3-D view of this simulation", class: "view3d-iframe",
      loading: "eager", allow: "fullscreen", referrerpolicy: "no-referrer",
      style: "display:block;width:100%;height:min(70vh,520px);border:1px solid var(--line);border-radius:8px",
    });
    const close = h("button", { type: "button", class: "link view3d-close" }, "Close the 3-D view");
    const pop = h("a", { href: url, target: "_blank", rel: "noopener noreferrer" }, "open it in a new tab");
    close.addEventListener("click", () => {
      this.frameBox.replaceChildren();
      this.element.dataset.state = "idle";
      this.say("");
    });
    this.frameBox.replaceChildren(frame, h("p", { class: "widget-note" }, [close, " · or ", pop]));
    this.element.dataset.state = "page";
    this.say("Drag to orbit, scroll to zoom. It follows this simulation: Run, Pause and the controls above drive both.");
  }
}

/** Mount the control into `host`; returns it (its `onResult` / `onError` take the answers). */
export function mountView3D(host, opts) {
  return new View3D(host, opts);
}
