// road (chapter 0): a car on a winding road, driven by the behaviour-cloned or the DAgger
// policy. The camera follows the car; the teal band is where the expert's demonstrations
// lie, the warm car leaves a trail, rings mark the steps where its steering slipped. An inset
// shows the whole road and the whole trail.

import { car, color, cross, polyline, dots, label, font } from "../draw.js";

const VIEW_WIDTH = 34;            // world units across the main view

/** World → canvas for a camera centred on (cx, cy) with `k` pixels per unit (y up). */
function camera(view, cx, cy, k, ox = view.width / 2, oy = view.height / 2) {
  return ([x, y]) => [ox + (x - cx) * k, oy - (y - cy) * k];
}

function drawRoad(ctx, pts, scene, k, { band = true } = {}) {
  // the crash margin, the asphalt, the edge lines, and the expert's band on top
  polyline(ctx, pts, { stroke: color("red", 0.1), width: 2 * scene.crash_width * k });
  polyline(ctx, pts, { stroke: color("muted"), width: 2 * scene.half_width * k + 2, alpha: 0.55 });
  polyline(ctx, pts, { stroke: color("bg"), width: 2 * scene.half_width * k });
  if (band) polyline(ctx, pts, { stroke: color("teal", 0.45), width: Math.max(2, 2 * scene.band_half_width * k) });
  polyline(ctx, pts, { stroke: color("muted"), width: 1, dash: [6, 8], alpha: 0.6 });
}

function drawCar(ctx, xy, heading, k, crashed) {
  const len = Math.max(10, 1.3 * k), wid = Math.max(6, 0.7 * k);
  car(ctx, xy, heading, len, wid);
  if (crashed) cross(ctx, xy, len * 0.7);
}

function drawInset(ctx, view, scene, frames, st) {
  const w = Math.min(220, view.width * 0.3), hgt = w * 0.62;
  const box = { x: view.width - w - 10, y: 10, w, h: hgt };
  const xs = scene.centre.map((p) => p[0]), ys = scene.centre.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const k = Math.min((box.w - 16) / (x1 - x0 || 1), (box.h - 16) / (y1 - y0 || 1));
  const map = camera(view, (x0 + x1) / 2, (y0 + y1) / 2, k, box.x + box.w / 2, box.y + box.h / 2);
  ctx.save();
  ctx.fillStyle = color("card");
  ctx.strokeStyle = color("line");
  ctx.lineWidth = 1;
  ctx.fillRect(box.x, box.y, box.w, box.h);
  ctx.strokeRect(box.x + 0.5, box.y + 0.5, box.w, box.h);
  ctx.restore();
  polyline(ctx, scene.centre.map(map), { stroke: color("muted"), width: Math.max(2, 2 * scene.half_width * k) , alpha: 0.5 });
  polyline(ctx, scene.centre.map(map), { stroke: color("teal"), width: 1.5 });
  polyline(ctx, frames.map((f) => map([f.x, f.y])), { stroke: color("warm"), width: 1.5 });
  if (st) dots(ctx, [map([st.x, st.y])], { fill: st.crashed ? color("red") : color("warm"), r: 3.5, stroke: color("ink") });
  // named under the box, so the label never sits on the road or the car inside it
  label(ctx, "inset: whole road", box.x + box.w, box.y + box.h + 15, { fill: color("muted"), size: 12, align: "right" });
}

export default {
  aspect: 16 / 9,
  legend: [
    { color: "teal", label: "expert's demonstrations (band)" },
    { color: "warm", label: "learner's car and trail" },
    { color: "ink", label: "ring on the trail: a slip (random wrong steering)" },
    { color: "red", label: "crash margin" },
  ],

  draw(ctx, view) {
    const scene = view.scene;
    if (!scene || !scene.centre) return;
    const st = view.state;
    const frames = (view.frames || []).filter((f) => typeof f.x === "number");
    const k = view.width / VIEW_WIDTH;
    const focus = st ? [st.x, st.y] : scene.centre[0];
    const map = camera(view, focus[0], focus[1], k);

    drawRoad(ctx, scene.centre.map(map), scene, k);
    polyline(ctx, frames.map((f) => map([f.x, f.y])), { stroke: color("warm"), width: 3 });
    const slips = frames.filter((f) => f.slipped).map((f) => map([f.x, f.y]));
    ctx.save();
    ctx.strokeStyle = color("ink");
    ctx.lineWidth = 2;
    for (const [x, y] of slips) { ctx.beginPath(); ctx.arc(x, y, 6, 0, 2 * Math.PI); ctx.stroke(); }
    ctx.restore();
    if (st) drawCar(ctx, map([st.x, st.y]), st.heading, k, st.crashed);

    if (view.width >= 480) drawInset(ctx, view, scene, frames, st);

    // the heads-up line
    const id = st?.method || view.params?.method || "bc";
    const method = view.labels[id] || id;
    const eps = view.params?.epsilon;
    label(ctx, `${method} policy${typeof eps === "number" ? ` · ε = ${eps.toFixed(3)}` : ""}`, 12, 22,
      { weight: 600, size: 14 });
    if (st) {
      const where = st.crashed ? "crashed" : st.on_road ? "on the road" : "off the road";
      label(ctx, `step ${st.step} / ${scene.horizon} · ${where}`, 12, 42,
        { fill: st.crashed ? color("red") : color("muted"), size: 12 });
    }
    if (view.summary && st) {
      const s = view.summary;
      const text = s.crashed ? `Crashed after ${s.steps} steps (${s.slips} slips)`
                             : `Made it: ${s.steps} steps, ${s.slips} slips, ${s.off_road_steps} off-road`;
      ctx.save();
      ctx.font = font(14, 600);
      const w = ctx.measureText(text).width + 20;
      ctx.fillStyle = color("card", 0.9);
      ctx.fillRect(view.width / 2 - w / 2, view.height - 44, w, 30);
      ctx.restore();
      label(ctx, text, view.width / 2, view.height - 24,
        { weight: 600, size: 14, align: "center", fill: s.crashed ? color("red") : color("ink") });
    }
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    return `step ${st.step} · slips ${st.slips} · off-road ${st.off_road_steps}` +
           ` · mistakes vs expert ${st.mistakes}${st.crashed ? " · crashed" : ""}`;
  },

  evaluateTable(data, labels) {
    const pct = (v) => `${(100 * v).toFixed(1)} %`;
    const rows = Object.entries(data.methods || {}).map(([name, m]) => [
      labels[name] || name, pct(m.crash_rate), m.mean_off_road_steps.toFixed(1),
      pct(m.expert_state_error), pct(m.own_state_error), m.mean_mistakes.toFixed(1),
      m.mean_slips.toFixed(1),
    ]);
    return {
      caption: `${data.episodes} episodes of ${data.horizon} steps at ε = ${data.epsilon}`,
      columns: ["", "crash rate", "off-road steps", "error on expert's states",
                "error on own states", "mistakes / episode", "slips / episode"],
      rows,
    };
  },
};
