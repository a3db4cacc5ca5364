// The lab result plots: pure functions draw(ctx, view, outcome) per outcome kind. They keep
// no state; lab.js sizes the canvas and calls drawOutcome again whenever it resizes.

import { axes, clear, color, dots, font, label, legend, polygon, polyline, scale } from "./draw.js";

const PAD = { left: 56, right: 16, top: 34, bottom: 46 };

function plotRect(x0, y0, w, h) {
  return { x: x0 + PAD.left, y: y0 + PAD.top, w: Math.max(40, w - PAD.left - PAD.right),
           h: Math.max(40, h - PAD.top - PAD.bottom) };
}

function title(ctx, text, x, y) {
  label(ctx, text, x, y, { size: 13, weight: 650, baseline: "top" });
}

/** DAgger: held-out drift per round with the student's aggregation, against BC and the expert. */
function drawDagger(ctx, view, o) {
  const r = plotRect(0, 0, view.width, view.height);
  const n = o.drift.length;
  const top = Math.max(...o.drift, o.bc_drift) * 1.12 || 1;
  const x = scale([0, Math.max(1, n - 1)], [r.x, r.x + r.w]);
  const y = scale([0, top], [r.y + r.h, r.y]);
  axes(ctx, r, x, y, { xlabel: "DAgger round (0 = behavior cloning)", ylabel: "held-out drift",
                       xticks: o.iterations });
  const bc = [[r.x, y(o.bc_drift)], [r.x + r.w, y(o.bc_drift)]];
  polyline(ctx, bc, { stroke: color("ink"), width: 1.5, dash: [6, 5] });
  polyline(ctx, [[r.x, y(o.expert_drift)], [r.x + r.w, y(o.expert_drift)]],
           { stroke: color("teal"), width: 1.5, dash: [2, 4] });
  const pts = o.drift.map((d, i) => [x(i), y(d)]);
  polyline(ctx, pts, { stroke: color("warm"), width: 2.5 });
  dots(ctx, pts, { fill: color("warm"), r: 4 });
  label(ctx, `BC ${o.bc_drift.toFixed(2)}`, r.x + r.w - 4, y(o.bc_drift) - 6,
        { fill: color("ink"), align: "right" });
  legend(ctx, [{ color: "warm", label: "your aggregation", kind: "line" },
               { color: "ink", label: "behavior cloning", kind: "line" },
               { color: "teal", label: "expert", kind: "line" }], r.x, 14);
}

/** Mean vs mode: the demos' histogram, the rock, the regressor's mean and the committed mode. */
function drawMeanVsMode(ctx, view, o) {
  const r = plotRect(0, 0, view.width, view.height);
  const lo = -1, hi = 1, bins = 40, width = (hi - lo) / bins;
  const counts = new Array(bins).fill(0);
  for (const a of o.demos) {
    const i = Math.min(bins - 1, Math.max(0, Math.floor((a - lo) / width)));
    counts[i] += 1;
  }
  const top = Math.max(...counts) * 1.25 || 1;
  const x = scale([lo, hi], [r.x, r.x + r.w]);
  const y = scale([0, top], [r.y + r.h, r.y]);
  polygon(ctx, [[x(-o.rock), r.y], [x(o.rock), r.y], [x(o.rock), r.y + r.h], [x(-o.rock), r.y + r.h]],
          { fill: color("red", 0.12) });
  label(ctx, "rock", x(0), r.y + 4, { fill: color("red"), align: "center", baseline: "top", weight: 600 });
  axes(ctx, r, x, y, { xlabel: "steering at the rock (− left, + right)", ylabel: "demos",
                       grid: false });
  ctx.save();
  ctx.fillStyle = color("teal", 0.75);
  counts.forEach((c, i) => {
    if (!c) return;
    const x0 = x(lo + i * width), x1 = x(lo + (i + 1) * width);
    ctx.fillRect(x0 + 0.5, y(c), Math.max(1, x1 - x0 - 1), y(0) - y(c));
  });
  ctx.restore();
  const clampX = (v) => x(Math.max(lo, Math.min(hi, v)));
  const side = (v) => (v > 0.2 ? "right" : "left");     // labels grow away from the plot's edge
  const nudge = (v) => (side(v) === "right" ? -6 : 6);
  if (Number.isFinite(o.mean)) {
    const mx = clampX(o.mean);
    polyline(ctx, [[mx, r.y + 20], [mx, r.y + r.h]], { stroke: color("blue"), width: 2.5 });
    label(ctx, `mean ${fmt2(o.mean)}`, mx + nudge(o.mean), r.y + 22,
          { fill: color("blue"), align: side(o.mean), baseline: "top", weight: 650 });
    label(ctx, `${fmt(o.mean_miss)} from the nearest demo`, mx + nudge(o.mean), r.y + 38,
          { fill: color("blue"), align: side(o.mean), baseline: "top" });
  }
  if (Number.isFinite(o.mode)) {
    const mx = clampX(o.mode);
    const ly = r.y + r.h * 0.45;
    polyline(ctx, [[mx, ly], [mx, r.y + r.h]], { stroke: color("warm"), width: 2.5, dash: [5, 4] });
    label(ctx, `mode ${fmt2(o.mode)}`, mx + nudge(o.mode), ly,
          { fill: color("warm"), align: side(o.mode), baseline: "top", weight: 650 });
  }
  legend(ctx, [{ color: "teal", label: "demonstrated swerves", kind: "box" },
               { color: "blue", label: "MSE regressor (mean)", kind: "line" },
               { color: "warm", label: "committed mode", kind: "line" }], r.x, 14);
}

/** GAIL: per-round discriminator accuracy, mean reward, steps survived out of the horizon
 *  (where log D's early-termination failure shows: its episodes shrink) and distance to the
 *  expert. Four panels in a row, a 2 × 2 grid, or stacked, as the width allows. */
function drawGail(ctx, view, o) {
  const horizon = Number.isFinite(o.horizon) && o.horizon > 0 ? o.horizon : undefined;
  const panels = [
    { key: "accuracy", title: "discriminator accuracy", stroke: "ink", lo: 0, hi: 1, ref: 0.5 },
    { key: "reward", title: "policy's mean reward", stroke: "warm", ref: 0 },
    { key: "steps", title: horizon ? `steps survived (of ${horizon})` : "steps survived",
      stroke: "blue", lo: 0, hi: horizon, ref: horizon, refLabel: horizon && `horizon ${horizon}` },
    { key: "distance", title: "distance to the expert", stroke: "teal", lo: 0 },
  ].filter((p) => (o[p.key] || []).some(Number.isFinite));
  if (o.curve) panels.push({ key: "curve", title: "your reward r(D)", draw: drawRewardCurve });
  const cols = gailColumns(view.width, panels.length);
  const rows = Math.ceil(panels.length / cols);
  const pw = view.width / cols, ph = view.height / rows;
  panels.forEach((p, i) => {
    const x0 = (i % cols) * pw, y0 = Math.floor(i / cols) * ph;
    const r = plotRect(x0, y0, pw, ph);
    if (p.draw) {
      p.draw(ctx, r, o[p.key]);
      title(ctx, p.title, x0 + 12, y0 + 10);
      return;
    }
    const vals = o[p.key].filter(Number.isFinite);
    const first = p.key === "distance" ? 0 : 1;
    const n = vals.length;
    // zero stays in view (log D's rewards are all below it), with a margin on the open sides
    const low = Math.min(0, ...vals), high = Math.max(0, ...vals), pad = 0.1 * (high - low || 1);
    const lo = p.lo ?? (low < 0 ? low - pad : 0), hi = p.hi ?? high + pad;
    const x = scale([first, first + Math.max(1, n - 1)], [r.x, r.x + r.w]);
    const y = scale([lo, hi], [r.y + r.h, r.y]);
    axes(ctx, r, x, y, { xlabel: "round" });
    if (p.ref !== undefined) {
      polyline(ctx, [[r.x, y(p.ref)], [r.x + r.w, y(p.ref)]], { stroke: color("muted"), width: 1, dash: [4, 4] });
      if (p.refLabel) {
        label(ctx, p.refLabel, r.x + r.w - 4, y(p.ref) + 4,
              { fill: color("muted"), align: "right", baseline: "top" });
      }
    }
    polyline(ctx, vals.map((v, j) => [x(first + j), y(v)]), { stroke: color(p.stroke), width: 2.2 });
    title(ctx, p.title, x0 + 12, y0 + 10);
  });
}

/** The student's reward over D ∈ [0, 1] beside GAIL's −log(1 − D) (dashed). Values that are
 *  not finite (an unclipped log at D = 1, log D at 0) are marked in red at the panel's edge
 *  with what they were, since a single one of them makes the policy-gradient step inf/NaN. */
function drawRewardCurve(ctx, r, c) {
  const pairs = (ys) => c.D.map((d, i) => [d, ys[i]]).filter(([, v]) => Number.isFinite(v));
  const yours = pairs(c.yours), ref = pairs(c.reference);
  const vals = [...yours, ...ref].map(([, v]) => v);
  const low = Math.min(0, ...vals), high = Math.max(0, ...vals), pad = 0.1 * (high - low || 1);
  const lo = low < 0 ? low - pad : 0, hi = high + pad;
  const x = scale([0, 1], [r.x, r.x + r.w]);
  const y = scale([lo, hi], [r.y + r.h, r.y]);
  axes(ctx, r, x, y, { xlabel: "D (1 = looks like the expert)" });
  polyline(ctx, ref.map(([d, v]) => [x(d), y(v)]), { stroke: color("muted"), width: 1.8, dash: [5, 4] });
  polyline(ctx, yours.map(([d, v]) => [x(d), y(v)]), { stroke: color("warm"), width: 2.2 });
  const marks = c.marks || [];
  for (const m of marks) {
    const py = m.value === "−∞" ? r.y + r.h - 5 : r.y + 5;
    dots(ctx, [[x(m.D), py]], { fill: color("red"), r: 4.5 });
  }
  legend(ctx, [{ color: "warm", label: "yours", kind: "line" }], r.x + 8, r.y + 10);
  legend(ctx, [{ color: "muted", label: "−log(1 − D), clipped", kind: "line" }], r.x + 8, r.y + 28);
  if (marks.length) {
    const shown = marks.slice(0, 3).map((m) => `${m.value} at D = ${m.D}`).join(", ");
    label(ctx, `● ${shown}${marks.length > 3 ? ", …" : ""}`, r.x + 8, r.y + 50,
          { fill: color("red"), weight: 650 });
  }
}

/** Panels per row of the GAIL plot: each panel wants about 250 px. */
function gailColumns(width, n) {
  if (width >= 250 * n) return n;
  if (width >= 560 && n > 2) return 2;
  return 1;
}

function fmt2(v) {
  const t = v.toFixed(2);
  return t === "-0.00" ? "0.00" : t;
}

function fmt(v) {
  return Number.isFinite(v) ? (+v.toPrecision(3)).toString() : String(v);
}

const DRAW = { dagger: drawDagger, mean_vs_mode: drawMeanVsMode, gail: drawGail };

/** The canvas height (CSS px) an outcome wants at a given width. */
export function outcomeHeight(outcome, width) {
  if (outcome?.kind === "gail") {
    const n = ["accuracy", "reward", "steps", "distance"].filter((k) => outcome[k]?.length).length
      + (outcome.curve ? 1 : 0) || 1;
    const rows = Math.ceil(n / gailColumns(width, n));
    return rows === 1 ? 280 : rows * (rows > 2 ? 200 : 230);
  }
  return Math.round(Math.min(340, Math.max(240, width * 0.42)));
}

/** Draw an outcome; returns false when there is nothing to plot. */
export function drawOutcome(ctx, view, outcome) {
  const draw = outcome && DRAW[outcome.kind];
  clear(ctx, view);
  if (!draw) return false;
  ctx.save();
  ctx.font = font(12);
  draw(ctx, view, outcome);
  ctx.restore();
  return true;
}
