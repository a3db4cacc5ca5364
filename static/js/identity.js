// The "reading as …" chip in the top bar, with an inline form to change the name.

import { fetchJSON, onIdentity, storedName, token, DEFAULT_NAME } from "./api.js";
import { h } from "./dom.js";

/** Render the identity chip into #identity; `getMe()` returns the latest /api/me or null. */
export function mountIdentity(el, getMe) {
  if (!el) return;
  const render = () => {
    const me = getMe();
    const name = me?.name || storedName();
    if (!token() || !name) { el.replaceChildren(); return; }
    const edit = h("button", { type: "button", class: "link" }, "change");
    edit.addEventListener("click", () => renderForm(name));
    el.replaceChildren(h("span", {}, [h("span", { class: "identity-prefix" }, "Reading as "),
                                  h("span", { class: "identity-name" }, name)]), edit);
  };
  const renderForm = (name) => {
    const input = h("input", { type: "text", value: name, "aria-label": "Your name", maxlength: "80" });
    const save = h("button", { type: "submit" }, "Save");
    const cancel = h("button", { type: "button", class: "link" }, "cancel");
    const form = h("form", {}, [input, save, cancel]);
    cancel.addEventListener("click", render);
    form.addEventListener("submit", async (e) => {
      e.preventDefault();
      const value = input.value.trim();
      if (!value) return;
      save.disabled = true;
      try {
        await changeName(value, getMe());
      } catch (err) {
        el.replaceChildren(h("span", {}, err.detail || err.message));
        setTimeout(render, 4000);
        return;
      }
      render();
    });
    el.replaceChildren(form);
    input.focus();
    input.select();
  };
  onIdentity(render);
  render();
  return render;
}

/** Rename: PATCH /api/me keeps the student's progress under the new name. */
export async function changeName(name, me) {
  await fetchJSON("/api/me", { method: "PATCH", body: { name } });
  window.localStorage.setItem("lecture.name", name);
  if (me) me.name = name;
}

export { DEFAULT_NAME };
