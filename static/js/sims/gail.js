// gail (chapters 5–6): each dot is a state–action pair z = (s, a). Teal: the expert's fixed
// demonstrations. Warm: the current policy's pairs. The shading is the discriminator's
// D(s, a) — teal where it says "expert", warm where it says "policy". Right: D's accuracy on
// fresh pairs and the energy distance between the two clouds, round by round.

import { color, scale, polyline, dots, label, axes } from "../draw.js";

const NARROW = 560;  // CSS px: below this the plots go under the field

/** v to d decimals with a true minus sign, never "−0.000" (a value that rounds to zero is 0). */
function fixed(v, d) {
  const t = Math.abs(v).toFixed(d);
  return v < 0 && Number(t) !== 0 ? `−${t}` : t;
}

function layout(view) {
  if (view.width < NARROW) {
    const padL = 52, padR = 12, padT = 40;
    const side = Math.min(view.width - padL - padR, view.height * 0.58);
    const top = padT + side + 58, h = view.height - top - 48;
    const w = (view.width - padL - padR - 56) / 2;
    return {
      field: { x: padL, y: padT, w: side, h: side },
      acc: { x: padL, y: top, w, h },
      dist: { x: padL + w + 56, y: top, w, h },
    };
  }
  const padL = 52, padT = 24, gap = 60, padR = 12, padB = 46;
  const side = Math.max(120, Math.min(view.height - padT - padB, (view.width - padL - gap - padR) * 0.58));
  const right = { x: padL + side + gap, w: view.width - padL - side - gap - padR };
  const ph = (side - 40) / 2;
  return {
    field: { x: padL, y: padT, w: side, h: side },
    acc: { x: right.x, y: padT, w: right.w, h: ph },
    dist: { x: right.x, y: padT + ph + 40, w: right.w, h: ph },
  };
}

function miniPlot(ctx, rect, values, { lo, hi, stroke, ylabel, refLine, refLabel, rounds }) {
  const x = scale([0, Math.max(rounds, values.length, 2)], [rect.x, rect.x + rect.w]);
  const y = scale([lo, hi], [rect.y + rect.h, rect.y]);
  axes(ctx, rect, x, y, { ylabel, yticks: [lo, (lo + hi) / 2, hi].map((v) => +v.toPrecision(2)) });
  if (refLine !== undefined) {
    polyline(ctx, [[rect.x, y(refLine)], [rect.x + rect.w, y(refLine)]], { stroke: color("muted"), width: 1, dash: [4, 4] });
    if (refLabel) label(ctx, refLabel, rect.x + rect.w - 4, y(refLine) + 14, { align: "right", fill: color("muted") });
  }
  const pts = values.map((v, i) => [x(i + 1), y(Math.max(lo, Math.min(hi, v)))]);
  polyline(ctx, pts, { stroke, width: 2 });
  dots(ctx, pts.slice(-1), { fill: stroke, r: 3.5 });
}

export default {
  get aspect() {
    return typeof window !== "undefined" && window.innerWidth < NARROW ? 0.62 : 16 / 9;
  },
  fps: 5,  // one adversarial round per frame: slow enough to watch the clouds merge
  legend: [
    { color: "teal", label: "expert pairs (s, a)" },
    { color: "warm", label: "policy pairs" },
  ],

  draw(ctx, view) {
    const scene = view.scene || {};
    const L = layout(view);
    const [s0, s1] = scene.s_range || [-0.5, 2.5];
    const [a0, a1] = scene.a_range || [-1.5, 1.5];
    const n = scene.grid || 24;
    const sx = scale([s0, s1], [L.field.x, L.field.x + L.field.w]);
    const sy = scale([a0, a1], [L.field.y + L.field.h, L.field.y]);
    const st = view.state;

    // the discriminator's field: D(s, a) on a grid, row-major with rows = actions (low → high)
    if (st && st.field && st.d_trained) {
      const cw = L.field.w / (n - 1), ch = L.field.h / (n - 1);
      ctx.save();
      for (let i = 0; i < n; i++) {
        for (let j = 0; j < n; j++) {
          const p = st.field[i * n + j] / 100;
          const px = sx(s0 + (j / (n - 1)) * (s1 - s0)) - cw / 2;
          const py = sy(a0 + (i / (n - 1)) * (a1 - a0)) - ch / 2;
          ctx.fillStyle = p >= 0.5 ? color("teal", 0.1 + 0.5 * (p - 0.5)) : color("warm", 0.1 + 0.5 * (0.5 - p));
          const x0 = Math.max(L.field.x, px), x1 = Math.min(L.field.x + L.field.w, px + cw);
          const y0 = Math.max(L.field.y, py), y1 = Math.min(L.field.y + L.field.h, py + ch);
          ctx.fillRect(x0, y0, x1 - x0 + 0.5, y1 - y0 + 0.5);
        }
      }
      ctx.restore();
    }
    axes(ctx, L.field, sx, sy, { xlabel: "state s", ylabel: "action a", grid: false });
    dots(ctx, (scene.expert || []).map(([s, a]) => [sx(s), sy(a)]), { fill: color("teal"), r: 3, alpha: 0.85 });
    if (st) {
      const inside = st.policy.filter(([s, a]) => s >= s0 && s <= s1 && a >= a0 && a <= a1);
      dots(ctx, inside.map(([s, a]) => [sx(s), sy(a)]), { fill: color("warm"), r: 3, alpha: 0.85 });
      const narrow = view.width < NARROW;
      const note = st.d_trained ? "shading: D(s, a) — teal = \"expert\", warm = \"policy\"" : "D not trained yet";
      label(ctx, `round ${st.round}`, L.field.x - (narrow ? 40 : 0), L.field.y - (narrow ? 26 : 8), { weight: 600 });
      label(ctx, note, L.field.x + (narrow ? -40 : 70), L.field.y - 8, { fill: color("muted") });
    }

    // accuracy and distance over rounds
    const rounds = scene.max_rounds || 40;
    const acc = (st && st.accuracy_history) || [];
    const dist = (st && st.distance_history) || [];
    miniPlot(ctx, L.acc, acc, { lo: 0.3, hi: 1, stroke: color("ink"), ylabel: "D accuracy", refLine: 0.5, refLabel: "coin flip", rounds });
    const dmax = Math.max(0.1, ...dist);
    miniPlot(ctx, L.dist, dist, { lo: 0, hi: +dmax.toPrecision(2), stroke: color("warm"), ylabel: "distance", rounds });
    label(ctx, "round", L.dist.x + L.dist.w / 2, L.dist.y + L.dist.h + 32, { align: "center", weight: 600 });
    if (view.width < NARROW) {
      label(ctx, "round", L.acc.x + L.acc.w / 2, L.acc.y + L.acc.h + 32, { align: "center", weight: 600 });
    }
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    const acc = st.accuracy === null || st.accuracy === undefined ? "—" : `${(100 * st.accuracy).toFixed(0)} %`;
    const dist = st.distance === null || st.distance === undefined ? "—" : fixed(st.distance, 3);
    const th = st.theta || {};
    const slope = th.theta1 ?? 0;
    const sign = slope < 0 && Number(Math.abs(slope).toFixed(2)) !== 0 ? "−" : "+";
    return `round ${st.round} · D accuracy ${acc} · distance ${dist} · policy a ≈ ${fixed(th.theta0 ?? 0, 2)} ` +
      `${sign} ${Math.abs(slope).toFixed(2)}·s, σ ${fixed(th.sigma ?? 0, 2)}`;
  },

  evaluateTable(data) {
    const pct = (v) => `${(100 * v).toFixed(1)} %`;
    return {
      caption: `${data.rounds} rounds of Train D + Policy step · final = mean of the last 10 rounds · ` +
        `distance = energy distance between policy and held-out expert pairs (reduced by ${pct(data.distance_reduction)})`,
      columns: ["", "first round", "final"],
      rows: [
        ["D's accuracy on fresh pairs", pct(data.initial_accuracy), pct(data.final_accuracy)],
        ["distance to the expert", fixed(data.initial_distance, 3), fixed(data.final_distance, 3)],
      ],
    };
  },
};
