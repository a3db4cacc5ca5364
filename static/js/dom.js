// Tiny DOM helpers shared by the widgets and pages: an element builder and the
// "coming soon" card that stands in for a widget that is not available yet.

/** h("div", {class: "x"}, [children]) → an element; null children are skipped. */
export function h(tag, attrs = {}, children = []) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === null || v === undefined || v === false) continue;
    el.setAttribute(k, v === true ? "" : String(v));
  }
  for (const c of [].concat(children)) {
    if (c === null || c === undefined || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}


/** A calm "coming soon" card in place of a widget. */
export function placeholder(el, { kicker, title, text }) {
  el.replaceChildren();
  const card = h("div", { class: "widget-card placeholder-card" }, [
    h("div", { class: "widget-head" }, [
      h("div", {}, [h("span", { class: "widget-kicker" }, kicker),
                    h("h3", { class: "widget-title" }, title)]),
    ]),
    h("div", { class: "placeholder-art", "aria-hidden": "true" }, "Coming soon"),
    h("p", { class: "widget-note" }, text),
  ]);
  el.appendChild(card);
  el.dataset.state = "placeholder";
}

