// Progress marks for chapter lists (home page cards and the chapter sidebar), computed from
// GET /api/me's progress and each list item's data attributes (data-chapter, data-sims,
// data-lab, data-quiz, written by server/routers/pages.py).

import { h } from "./dom.js";

/** The marks one chapter has earned: [{text, label, partial?}]. */
export function marksFor({ chapter, sims, lab, quiz }, progress) {
  if (!progress) return [];
  const out = [];
  const id = Number(chapter);
  const simIds = (sims || "").split(/\s+/).filter(Boolean);
  if ((progress.chapters_opened || []).includes(id)) out.push({ text: "✓ Read", label: "chapter opened" });
  const q = quiz && progress.quizzes?.[quiz];
  if (q?.correct) out.push({ text: "✓ Quiz", label: "quiz answered correctly" });
  else if (q) out.push({ text: "Quiz tried", label: `quiz attempted ${q.attempts} times, not yet correct`, partial: true });
  if (simIds.length && simIds.every((s) => (progress.sims_run || []).includes(s))) {
    out.push({ text: "✓ Sim", label: "simulation run" });
  }
  const score = lab ? progress.labs?.[lab] : undefined;
  if (score !== undefined && score !== null) {
    out.push({ text: "✓ Lab", label: `lab submitted, best score ${score}` });
  }
  return out;
}

/** Write marks into every [data-chapter] item under `root`; returns a short summary. */
export function applyMarks(root, progress) {
  const items = root.querySelectorAll("[data-chapter]");
  let opened = 0;
  for (const item of items) {
    const marks = marksFor(item.dataset, progress);
    const isOpened = marks.some((m) => m.label === "chapter opened");
    opened += isOpened ? 1 : 0;
    item.classList.toggle("is-opened", isOpened);
    const box = item.querySelector("[data-marks]");
    if (!box) continue;
    box.replaceChildren(...marks.map((m) =>
      h("span", { class: `mark${m.partial ? " mark-partial" : ""}`, title: m.label },
        [h("span", { "aria-hidden": "true" }, m.text), h("span", { class: "visually-hidden" }, m.label)])));
  }
  const quizzes = Object.values(progress?.quizzes || {});
  return { opened, chapters: items.length, quizzesCorrect: quizzes.filter((q) => q.correct).length };
}
