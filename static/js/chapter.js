// Chapter page wiring: record the visit, mount the sim, quiz and lab widgets into the
// fragment's placeholders, and keep the sidebar's progress marks current.

import api, { ensureStudent, fetchJSON, me } from "./api.js";
import { applyMarks } from "./progress.js";
import { mountIdentity } from "./identity.js";
import { placeholder } from "./dom.js";
import { mountQuiz } from "./quiz.js";

const body = document.body;
const chapterId = Number(body.dataset.chapter);
const article = document.getElementById("chapter-body");
const nav = document.getElementById("chapter-nav");
// which widget modules exist (the server lists them), so a missing one is never requested
const simModules = new Set((body.dataset.simModules || "").split(/\s+/).filter(Boolean));
const hasLabModule = body.dataset.labModule === "1";

let current = null;
const identity = mountIdentity(document.getElementById("identity"), () => current);

if (nav && window.matchMedia("(max-width: 60rem)").matches) nav.open = false;

function markSidebar() {
  if (current && nav) applyMarks(nav, current.progress);
}

async function refreshMe() {
  try { current = await me(); } catch (e) { console.warn("progress unavailable:", e.message); }
  identity?.();
  markSidebar();
  return current;
}

async function listOrEmpty(path) {
  try { return await fetchJSON(path); } catch (e) {
    console.warn(`${path}: ${e.detail || e.message}`);
    return [];
  }
}

async function mountLabs(els) {
  if (!els.length) return;
  let mod = null;
  if (hasLabModule) {
    try { mod = await import("./lab.js"); } catch (e) { console.warn("lab widget unavailable:", e.message); }
  }
  for (const el of els) {
    if (mod && typeof mod.mountLab === "function") {
      try { await mod.mountLab(el, api); continue; } catch (e) { console.error("mountLab failed", e); }
    }
    placeholder(el, { kicker: "Coding lab", title: el.dataset.lab,
                      text: "This coding lab is coming soon. You will write a small function here and have it graded on the spot." });
  }
}

async function main() {
  if (!article) return;
  try {
    await ensureStudent();
    // opening the chapter through the API records the visit
    await fetchJSON(`/api/chapters/${chapterId}`);
  } catch (e) {
    console.warn("could not record the visit:", e.detail || e.message);
  }
  const simEls = [...article.querySelectorAll(".sim-widget[data-sim]")];
  const quizEls = [...article.querySelectorAll(".quiz-widget[data-quiz]")];
  const labEls = [...article.querySelectorAll(".lab-widget[data-lab]")];
  const [sims, quizzes] = await Promise.all([
    simEls.length ? listOrEmpty("/api/sims") : [],
    quizEls.length ? listOrEmpty("/api/quizzes") : [],
    refreshMe(),
  ]);
  // the widget framework loads only on pages that have a simulation
  const { mountSim } = simEls.length ? await import("./simwidget.js") : {};
  for (const el of simEls) {
    const simId = el.dataset.sim;
    mountSim(el, { simId, info: sims.find((s) => s.id === simId) || null, hasModule: simModules.has(simId) });
  }
  for (const el of quizEls) {
    const qid = el.dataset.quiz;
    mountQuiz(el, {
      quiz: quizzes.find((q) => q.id === qid),
      saved: current?.progress?.quizzes?.[qid],
      onAnswer: () => refreshMe(),
    });
  }
  await mountLabs(labEls);
  // a sim run is recorded by the server on `run`: refresh the marks shortly after
  article.addEventListener("sim-run", () => setTimeout(refreshMe, 800));
  document.addEventListener("visibilitychange", () => { if (!document.hidden) refreshMe(); });
}

main();
