// bounds (chapter 2): the two cost bounds ε·H² (BC, warm) and ε·H (DAgger, teal) against the
// horizon H on log–log axes, where a power law is a straight line whose slope is its exponent.
// Run sweeps the horizon and drives a small fleet of cars per policy (thin lines: their
// running mistake count); Measure adds points measured on the road world, one horizon at a
// time as the server reports them, and the fitted slopes. BC's curve is capped at H (no
// episode of H steps costs more than H mistakes); dots measured at another ε or H are cleared.

import { color, scale, axes, polyline, dots, label, legend } from "../draw.js";

const log10 = Math.log10;

function layout(view) {
  const narrow = view.width < 520;       // phones: the headline takes three short rows
  const padL = 64, padR = 18, padT = narrow ? 70 : 52, padB = 56;
  return { narrow, x: padL, y: padT, w: Math.max(60, view.width - padL - padR),
           h: Math.max(60, view.height - padT - padB) };
}

/** The measured points to show: a measurement under way, else the latest finished one —
 *  only while they were measured at the sliders' ε and H (else `stale`: press Measure again). */
function measured(view, eps, maxH) {
  const p = view.progress;
  let m = null;
  if (p && p.data && p.data.horizons && p.done < p.total && ["measure", "evaluate"].includes(p.task)) {
    m = { ...p.data, partial: true };
  } else {
    const r = view.results || {};
    m = r.measure || r.evaluate || null;
  }
  if (m && (m.epsilon !== eps || m.max_horizon !== maxH)) return { stale: true };
  return m;
}

/** BC's bound, capped at one mistake per step. */
const bcBound = (eps, h) => Math.min(eps * h * h, h);

function powersOf10(lo, hi) {
  const out = [];
  for (let e = Math.floor(log10(lo)); e <= Math.ceil(log10(hi)); e++) {
    const v = 10 ** e;
    if (v >= lo * 0.999 && v <= hi * 1.001) out.push(v);
  }
  return out;
}

const fmt = (v) => (v >= 1 ? String(+v.toPrecision(3)) : String(+v.toPrecision(1)));

export default {
  // a phone gets a taller canvas: the headline rows and axis labels leave the plot room
  get aspect() {
    return typeof window !== "undefined" && window.innerWidth < 520 ? 0.8 : 4 / 3;
  },
  legend: [
    { color: "warm", label: "BC: ε·H² bound, measured cost" },
    { color: "teal", label: "DAgger: ε·H bound, measured cost" },
    { color: "muted", label: "H (one mistake every step)" },
  ],

  draw(ctx, view) {
    const rect = layout(view);
    const params = view.params || {};
    const eps = params.epsilon;
    const maxH = params.max_horizon;
    if (eps == null || maxH == null) return;
    const got = measured(view, eps, maxH);
    const stale = !!(got && got.stale);
    const m = stale ? null : got;

    const hi0 = Math.max(bcBound(eps, maxH), maxH, ...(m ? m.bc_cost : []));
    const positives = m ? [...m.bc_cost, ...m.dagger_cost].filter((v) => v > 0) : [];
    const lo0 = Math.min(eps, ...positives) / 2;
    const x = scale([0, log10(maxH)], [rect.x, rect.x + rect.w]);
    const y = scale([log10(lo0), log10(hi0 * 1.5)], [rect.y + rect.h, rect.y]);
    const X = (h) => x(log10(h)), Y = (c) => y(log10(Math.max(c, lo0)));
    const hticks = powersOf10(1, maxH).concat([maxH]).filter((v, i, a) => a.indexOf(v) === i);
    axes(ctx, rect, x, y, {
      xlabel: "horizon H (steps, log scale)",
      ylabel: rect.narrow ? "mistakes / episode" : "cost: mistakes per episode (log)",
      xticks: hticks.map(log10), yticks: powersOf10(lo0, hi0 * 1.5).map(log10),
      xfmt: (v) => fmt(10 ** v), yfmt: (v) => fmt(10 ** v),
    });

    // the theory, clipped to the plot, and the every-step ceiling
    ctx.save();
    ctx.beginPath();
    ctx.rect(rect.x, rect.y, rect.w, rect.h);
    ctx.clip();
    const hs = [];
    for (let i = 0; i <= 80; i++) hs.push(10 ** (log10(maxH) * i / 80));
    polyline(ctx, hs.map((h) => [X(h), Y(h)]), { stroke: color("muted"), width: 1.5, dash: [2, 4] });
    polyline(ctx, hs.map((h) => [X(h), Y(bcBound(eps, h))]), { stroke: color("warm"), width: 3 });
    polyline(ctx, hs.map((h) => [X(h), Y(eps * h)]), { stroke: color("teal"), width: 3 });

    // the live fleet's running cost (frames of this run) and the cursor
    const frames = (view.frames || []).filter((f) => f.h > 0);
    polyline(ctx, frames.map((f) => [X(f.h), Y(f.bc_cost)]), { stroke: color("warm"), width: 1.5, alpha: 0.7 });
    polyline(ctx, frames.map((f) => [X(f.h), Y(f.dagger_cost)]), { stroke: color("teal"), width: 1.5, alpha: 0.7 });
    const st = view.state;
    if (st && st.h > 0) {
      polyline(ctx, [[X(st.h), rect.y], [X(st.h), rect.y + rect.h]], { stroke: color("ink"), width: 1, alpha: 0.35 });
      dots(ctx, [[X(st.h), Y(st.bc_bound)]], { fill: color("warm"), r: 4 });
      dots(ctx, [[X(st.h), Y(st.dagger_bound)]], { fill: color("teal"), r: 4 });
    }

    // measured points
    if (m) {
      const pts = (key) => m.horizons.map((h, i) => [X(h), Y(m[key][i])]).filter((_, i) => m[key][i] > 0);
      dots(ctx, pts("bc_cost"), { fill: color("warm"), r: 5.5, stroke: color("ink") });
      dots(ctx, pts("dagger_cost"), { fill: color("teal"), r: 5.5, stroke: color("ink") });
    }
    ctx.restore();

    // headline and slopes: one row each on a phone, two columns otherwise
    const right = rect.narrow ? rect.x : rect.x + rect.w;
    const align = rect.narrow ? "left" : "right";
    label(ctx, `ε = ${eps}`, rect.x, 20, { weight: 600, size: 14 });
    if (st && st.h > 0) {
      label(ctx, `H = ${st.h}:  min(ε·H², H) = ${fmt(st.bc_bound)}   ε·H = ${fmt(st.dagger_bound)}`, rect.x, 40,
        { fill: color("muted"), size: 12 });
    }
    const rowY = rect.narrow ? 60 : 20;
    if (m) {
      let text;
      if (m.partial) text = `measuring… ${m.horizons.length} horizons so far`;
      else {
        const s = (v) => (v === null || v === undefined ? "—" : v.toFixed(2));
        text = `fitted slope: BC ${s(m.bc_slope)}, DAgger ${s(m.dagger_slope)}` +
               (rect.narrow ? "" : " (theory 2 and 1)");
      }
      label(ctx, text, right, rowY, { weight: 600, size: 13, align });
      if (!m.partial && m.epsilon * Math.max(...m.horizons) > 1 && !rect.narrow) {
        label(ctx, "ε·H > 1 here: a lost car errs at most once per step, so BC's cost bends toward H",
          rect.x + rect.w, rect.y + rect.h - 8, { fill: color("muted"), size: 12, align: "right" });
      }
    } else {
      const hint = stale ? "ε or H changed: press Measure again" : "Measure adds the road's cost";
      label(ctx, hint, right, rowY, { fill: color("muted"), size: 12, align });
    }
    if (!rect.narrow) {
      legend(ctx, [{ color: "ink", label: "dots: measured on the road", kind: "dot" },
                   { color: "ink", label: "thin: live cars", kind: "line" }],
             rect.x + 10, rect.y + 14, { size: 12 });
    }
  },

  status(view) {
    const st = view.state;
    if (!st || !st.h) return "";
    return `H ${st.h} · live cars' mistakes: BC ${st.bc_cost.toFixed(1)}, DAgger ${st.dagger_cost.toFixed(1)}`;
  },

  evaluateTable(data, labels) {
    const e = data.epsilon;
    const n = (v) => (v === null || v === undefined ? "—" : (+v).toPrecision(3));
    return [
      {
        caption: `Mistakes per episode at ε = ${e}, ${data.episodes} episodes per horizon`,
        columns: ["H", `${labels.bc} measured`, "min(ε·H², H)", `${labels.dagger} measured`, "ε·H"],
        rows: data.horizons.map((h, i) => [String(h), n(data.bc_cost[i]), n(bcBound(e, h)),
                                           n(data.dagger_cost[i]), n(e * h)]),
      },
      {
        caption: "Log–log slope of cost against H",
        columns: ["", "measured", "theory"],
        rows: [[labels.bc, n(data.bc_slope), "2"], [labels.dagger, n(data.dagger_slope), "1"]],
      },
    ];
  },
};
