// wind (chapter 4): a robot holds a centre line in a wind it is not told. Warm: the robot,
// driven by the student (history or memoryless). Teal: the privileged teacher's ghost, run
// from the same start under the same wind and gusts. Right: the true wind (teal, what the
// teacher is handed) and the student's estimate (warm). Bottom: distance from the line.

import { color, scale, polyline, dots, label, axes } from "../draw.js";

const NARROW = 560;  // CSS px: below this the canvas gets taller and the panels narrower

function layout(view) {
  const narrow = view.width < NARROW;
  const padL = 52, padR = 12, padT = narrow ? 40 : 24, gap = narrow ? 10 : 18;
  const arrowW = narrow ? 92 : Math.max(86, Math.min(150, view.width * 0.2));
  const plotW = view.width - padL - padR - arrowW - gap;
  const trackH = Math.round((view.height - padT) * 0.56);
  const errTop = padT + trackH + 34;
  return {
    track: { x: padL, y: padT, w: plotW, h: trackH },
    err: { x: padL, y: errTop, w: plotW, h: view.height - errTop - 44 },
    arrows: { x: padL + plotW + gap, y: padT, w: arrowW, h: trackH },
  };
}

function arrow(ctx, x, y0, y1, stroke, width) {
  if (Math.abs(y1 - y0) < 2) {
    dots(ctx, [[x, y0]], { fill: stroke, r: 3 });
    return;
  }
  polyline(ctx, [[x, y0], [x, y1]], { stroke, width });
  const dir = Math.sign(y1 - y0);
  const head = Math.min(10, Math.abs(y1 - y0));
  ctx.save();
  ctx.fillStyle = stroke;
  ctx.beginPath();
  ctx.moveTo(x, y1 + dir * 2);
  ctx.lineTo(x - 7, y1 - dir * head);
  ctx.lineTo(x + 7, y1 - dir * head);
  ctx.closePath();
  ctx.fill();
  ctx.restore();
}

export default {
  get aspect() {
    return typeof window !== "undefined" && window.innerWidth < NARROW ? 0.9 : 16 / 10;
  },
  legend: [
    { color: "warm", label: "robot, driven by the student you chose (never told the wind)" },
    { color: "teal", label: "teacher's ghost (told the wind)" },
  ],

  draw(ctx, view) {
    const scene = view.scene || {};
    const L = layout(view);
    const dt = scene.dt || 0.05;
    const T = (scene.steps || 240) * dt;
    const lat = scene.lateral_range || 0.5;
    const wmax = scene.wind_range || 1.5;
    const st = view.state;
    const frames = (view.frames || []).filter((f) => f && f.t !== undefined && (!st || f.t <= st.t));

    // ---- the track: offset from the centre line over time (up = the wind's + direction) ----
    const tx = scale([0, T], [L.track.x, L.track.x + L.track.w]);
    const ty = scale([-lat, lat], [L.track.y + L.track.h, L.track.y]);
    axes(ctx, L.track, tx, ty, { ylabel: "offset", yticks: [-lat, -lat / 2, 0, lat / 2, lat], xticks: [] });
    polyline(ctx, [[tx(0), ty(0)], [tx(T), ty(0)]], { stroke: color("ink"), width: 1.5, dash: [8, 6], alpha: 0.8 });
    label(ctx, "centre line", L.track.x + 6, ty(-lat) - 6, { fill: color("muted") });
    const clamp = (v) => Math.max(-lat, Math.min(lat, v));
    polyline(ctx, frames.map((f) => [tx(f.t * dt), ty(clamp(f.ghost))]), { stroke: color("teal"), width: 2, alpha: 0.9 });
    polyline(ctx, frames.map((f) => [tx(f.t * dt), ty(clamp(f.x))]), { stroke: color("warm"), width: 2.5 });
    if (st) {
      dots(ctx, [[tx(st.t * dt), ty(clamp(st.ghost))]], { fill: color("teal"), r: 5, stroke: color("card") });
      dots(ctx, [[tx(st.t * dt), ty(clamp(st.x))]], { fill: color("warm"), r: 7, stroke: color("card") });
      const name = view.labels[st.student] || st.student;
      const narrow = view.width < NARROW;
      const who = st.student === "history" && !narrow ? `Student: ${name} (last ${scene.history || 50} steps)`
                                                      : `Student: ${name}`;
      label(ctx, `${who} · t = ${(st.t * dt).toFixed(1)} s`, L.track.x - (narrow ? 40 : 0),
        L.track.y - (narrow ? 26 : 8), { weight: 600 });
    }

    // ---- wind arrows: true wind vs the student's estimate ----
    const A = L.arrows;
    const ay = scale([-wmax, wmax], [A.y + A.h - 12, A.y + 26]);
    ctx.save();
    ctx.strokeStyle = color("line");
    ctx.strokeRect(A.x + 0.5, A.y + 0.5, A.w - 1, A.h - 1);
    ctx.restore();
    polyline(ctx, [[A.x + 6, ay(0)], [A.x + A.w - 6, ay(0)]], { stroke: color("muted"), width: 1, dash: [3, 4] });
    label(ctx, "Wind", A.x + A.w / 2, A.y + 14, { align: "center", weight: 600 });
    if (st) {
      const xTrue = A.x + A.w * 0.27, xEst = A.x + A.w * 0.73;
      arrow(ctx, xTrue, ay(0), ay(st.wind), color("teal"), 5);
      arrow(ctx, xEst, ay(0), ay(Math.max(-wmax, Math.min(wmax, st.estimate))), color("warm"), 5);
      label(ctx, "True", xTrue, A.y + A.h + 14, { align: "center", fill: color("teal"), weight: 600 });
      label(ctx, "Guess", xEst, A.y + A.h + 14, { align: "center", fill: color("warm"), weight: 600 });
      label(ctx, st.wind.toFixed(2), xTrue, A.y + A.h + 30, { align: "center", fill: color("muted") });
      label(ctx, st.estimate.toFixed(2), xEst, A.y + A.h + 30, { align: "center", fill: color("muted") });
    }

    // ---- distance from the line over time ----
    const emax = Math.max(0.1, ...frames.map((f) => Math.max(Math.abs(f.x), Math.abs(f.ghost))));
    const ex = scale([0, T], [L.err.x, L.err.x + L.err.w]);
    const ey = scale([0, emax * 1.05], [L.err.y + L.err.h, L.err.y]);
    axes(ctx, L.err, ex, ey, { xlabel: "time (s)", ylabel: "|offset|", yticks: [0, +(emax / 2).toPrecision(1)] });
    polyline(ctx, frames.map((f) => [ex(f.t * dt), ey(Math.abs(f.ghost))]), { stroke: color("teal"), width: 1.5 });
    polyline(ctx, frames.map((f) => [ex(f.t * dt), ey(Math.abs(f.x))]), { stroke: color("warm"), width: 1.5 });
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    const dt = (view.scene && view.scene.dt) || 0.05;
    return `t ${(st.t * dt).toFixed(1)} s · wind ${st.wind.toFixed(2)} · student's guess ${st.estimate.toFixed(2)}` +
      ` · robot off by ${Math.abs(st.x).toFixed(3)}, teacher ${Math.abs(st.ghost).toFixed(3)}`;
  },

  evaluateTable(data, labels) {
    const f = (v) => (v === undefined || v === null ? "—" : v.toFixed(3));
    const rows = Object.entries(data.methods || {}).map(([k, m]) => [
      labels[k] || k, f(m.error), f(m.early_error), f(m.late_error), f(m.wind_estimate_error),
    ]);
    return {
      caption: `${data.episodes} episodes at wind ${f(data.wind)}, the same gusts for every policy · ` +
        "error = mean distance from the centre line (early = first 20 %, late = second half) · " +
        "wind guess error = mean |ŵ − w| in the second half (the teacher is told w)",
      columns: ["", "error", "early", "late", "wind guess error"],
      rows,
    };
  },
};
