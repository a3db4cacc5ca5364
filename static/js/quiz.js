// The quiz widget: one question, its choices as radio buttons, Submit, and the verdict with
// the explanation shown in the page. The last answer and its explanation come back from
// /api/me after a reload.

import { fetchJSON } from "./api.js";
import { h, placeholder } from "./dom.js";

/**
 * Mount a quiz into its placeholder. `quiz` is the public entry from GET /api/quizzes;
 * `saved` is progress.quizzes[id] from GET /api/me (or undefined); `onAnswer(result)` is
 * called after each graded answer (the page updates its progress marks).
 */
export function mountQuiz(el, { quiz, saved, onAnswer = () => {} }) {
  if (!quiz) {
    placeholder(el, { kicker: "Quiz", title: "Check yourself",
                      text: "This chapter's question is coming soon." });
    return;
  }
  const name = `quiz-${quiz.id}`;
  const legendId = `${name}-q`;
  const radios = [];
  const rows = quiz.choices.map((text, i) => {
    const input = h("input", { type: "radio", name, value: i, id: `${name}-${i}` });
    radios.push(input);
    return h("label", { class: "quiz-choice", for: `${name}-${i}` }, [input, h("span", {}, text)]);
  });
  const submit = h("button", { type: "submit", class: "primary" }, "Check answer");
  const attempts = h("span", { class: "quiz-attempts" });
  const feedback = h("div", { class: "quiz-feedback", role: "status", "aria-live": "polite", hidden: "" });
  const form = h("form", { class: "quiz-form", novalidate: "" }, [
    h("fieldset", {}, [
      h("legend", { id: legendId }, quiz.question),
      h("div", { class: "quiz-choices" }, rows),
    ]),
    h("div", { class: "quiz-actions" }, [submit, attempts]),
    feedback,
  ]);
  const card = h("div", { class: "widget-card quiz-card" }, [
    h("div", { class: "widget-head" }, h("span", { class: "widget-kicker" }, "Quiz")),
    form,
  ]);
  el.replaceChildren(card);
  el.dataset.state = "live";

  const selected = () => radios.findIndex((r) => r.checked);
  const syncButton = () => { submit.disabled = selected() < 0; };
  radios.forEach((r) => r.addEventListener("change", () => {
    rows.forEach((row) => row.classList.remove("is-correct", "is-wrong"));
    syncButton();
  }));

  function show({ correct, explanation, attempt, choice }) {
    rows.forEach((row, i) => {
      row.classList.toggle("is-correct", i === choice && correct);
      row.classList.toggle("is-wrong", i === choice && !correct);
    });
    feedback.className = `quiz-feedback ${correct ? "is-correct" : "is-wrong"}`;
    feedback.replaceChildren(
      h("span", { class: "quiz-verdict" }, correct ? "Correct." : "Not quite."),
      h("p", {}, explanation || ""),
    );
    feedback.hidden = false;
    if (attempt) {
      attempts.textContent = `${attempt} attempt${attempt === 1 ? "" : "s"}` +
        (correct ? "" : " · try another choice");
    }
  }

  function showError(message) {
    feedback.className = "quiz-feedback is-error";
    feedback.replaceChildren(h("span", { class: "quiz-verdict" }, "Could not check that answer."),
                             h("p", {}, message));
    feedback.hidden = false;
  }

  if (saved && Number.isInteger(saved.last_choice) && radios[saved.last_choice]) {
    radios[saved.last_choice].checked = true;
    const correct = saved.last_correct ?? saved.correct;
    show({ correct, explanation: saved.explanation, attempt: saved.attempts, choice: saved.last_choice });
  }
  syncButton();

  form.addEventListener("submit", async (e) => {
    e.preventDefault();
    const choice = selected();
    if (choice < 0) return;
    submit.disabled = true;
    submit.textContent = "Checking…";
    try {
      const res = await fetchJSON(`/api/quizzes/${encodeURIComponent(quiz.id)}/answers`,
                                  { method: "POST", body: { choice }, student: true });
      show({ ...res, choice });
      onAnswer({ quiz: quiz.id, choice, ...res });
    } catch (err) {
      showError(err.detail || err.message);
    } finally {
      submit.textContent = "Check answer";
      syncButton();
    }
  });
}
