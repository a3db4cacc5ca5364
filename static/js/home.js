// Home page wiring: the welcome (name) form on a first visit, and progress marks on the
// chapter list.

import { ensureStudent, me, token, DEFAULT_NAME } from "./api.js";
import { applyMarks } from "./progress.js";
import { mountIdentity } from "./identity.js";
import { h } from "./dom.js";

let current = null;
const identity = mountIdentity(document.getElementById("identity"), () => current);

async function refresh() {
  try {
    current = await me();
  } catch (e) {
    console.warn("could not load progress:", e.detail || e.message);
    return;
  }
  identity?.();
  const list = document.querySelector(".chapter-list");
  if (!list || !current) return;
  const s = applyMarks(list, current.progress);
  const line = document.getElementById("toc-progress");
  if (line) {
    line.textContent = `${s.opened} of ${s.chapters} chapters opened · ${s.quizzesCorrect} quiz` +
      `${s.quizzesCorrect === 1 ? "" : "zes"} answered correctly`;
  }
  const start = document.getElementById("start-link");
  const opened = current.progress?.chapters_opened || [];
  if (start && opened.length) {
    const next = [...list.querySelectorAll("[data-chapter]")]
      .map((li) => Number(li.dataset.chapter)).find((id) => !opened.includes(id));
    if (next !== undefined) {
      start.href = `/chapters/${next}`;
      start.textContent = `Continue with chapter ${next}`;
    }
  }
}

function welcome() {
  const box = document.getElementById("welcome");
  if (!box || token()) return;
  const input = h("input", { type: "text", id: "welcome-name", placeholder: DEFAULT_NAME,
                             autocomplete: "nickname", maxlength: "80" });
  const go = h("button", { type: "submit", class: "primary" }, "Save my name");
  const form = h("form", {}, [input, go]);
  box.replaceChildren(
    h("p", {}, [h("label", { for: "welcome-name" }, "What should we call you? "),
                h("span", { class: "widget-note" }, "Your progress is kept in this browser; the name is only for your instructor.")]),
    form);
  box.hidden = false;
  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    go.disabled = true;
    try {
      await ensureStudent(input.value.trim() || DEFAULT_NAME);
      box.replaceChildren(h("p", {}, `Welcome, ${input.value.trim() || DEFAULT_NAME}. Start whenever you like.`));
      await refresh();
    } catch (err) {
      go.disabled = false;
      box.append(h("p", { class: "widget-note" }, err.detail || err.message));
    }
  });
}

welcome();
refresh();
