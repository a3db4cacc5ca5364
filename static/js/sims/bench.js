// bench (chapter 8): the whole winding lane, forking around the red rock. The teal band is
// where the two demonstrators drove (one always left, one always right); the warm car and its
// trail are the chosen learner; chunk policies also show the positions they plan to drive
// through (dashed). A red cross marks a failure: off the lane, or on the rock.

import { car, color, cross, polyline, polygon, dots, label, font } from "../draw.js";

const FAILURES = { lane_departure: "left the lane", rock_hit: "hit the rock", timeout: "ran out of time" };

const NARROW = 560;   // below this canvas width the camera follows the car over 9 lane units

/** World → canvas (y up) fitting the lane between x0 and x1: the whole lane on a wide canvas,
 * a window around the car on a narrow one. */
function fitLane(view, scene, carX) {
  const xs = scene.x;
  let [x0, x1] = [xs[0], xs[xs.length - 1]];
  if (view.width < NARROW) {
    const span = 9;
    const start = Math.min(Math.max((carX ?? x0) - span / 3, x0), x1 - span);
    [x0, x1] = [start, start + span];
  }
  const ys = [];
  xs.forEach((x, i) => { if (x >= x0 - 0.5 && x <= x1 + 0.5) ys.push(scene.left_edge[i], scene.right_edge[i]); });
  const [y0, y1] = [Math.min(...ys), Math.max(...ys)];
  const pad = 10, top = 46, bottom = view.width < NARROW ? 10 : 44;   // heads-up line, banner
  const k = Math.min((view.width - 2 * pad) / (x1 - x0), (view.height - top - bottom) / (y1 - y0));
  const ox = (view.width - k * (x1 - x0)) / 2, oy = top + (view.height - top - bottom - k * (y1 - y0)) / 2;
  const map = ([x, y]) => [ox + (x - x0) * k, oy + (y1 - y) * k];
  return { map, k };
}

function drawLane(ctx, scene, map, k) {
  const left = scene.x.map((x, i) => map([x, scene.left_edge[i]]));
  const right = scene.x.map((x, i) => map([x, scene.right_edge[i]]));
  polygon(ctx, left.concat(right.slice().reverse()), { fill: color("bg") });
  polyline(ctx, left, { stroke: color("muted"), width: 1.5 });
  polyline(ctx, right, { stroke: color("muted"), width: 1.5 });
  // the demonstrators' band, one per fork
  for (const path of Object.values(scene.expert_paths)) {
    polyline(ctx, path.map(map), { stroke: color("teal", 0.35), width: Math.max(3, 2 * scene.band_half_width * k) });
  }
  const r = scene.rock;
  ctx.save();
  const [rx, ry] = map([r.x, r.y]);
  ctx.fillStyle = color("red");
  ctx.beginPath();
  ctx.arc(rx, ry, Math.max(4, r.r * k), 0, 2 * Math.PI);
  ctx.fill();
  ctx.restore();
  return [rx, ry];
}

/** The car, sized to the lane scale ``k`` (px per lane unit). */
function drawCar(ctx, xy, heading, k) {
  car(ctx, xy, heading, Math.max(12, 0.5 * k), Math.max(7, 0.26 * k));
}

function banner(ctx, view, text, fill) {
  ctx.save();
  ctx.font = font(14, 600);
  const w = ctx.measureText(text).width + 20;
  ctx.fillStyle = color("card", 0.92);
  ctx.fillRect(view.width / 2 - w / 2, view.height - 40, w, 28);
  ctx.restore();
  label(ctx, text, view.width / 2, view.height - 21, { weight: 600, size: 14, align: "center", fill });
}

export default {
  // the whole lane is long and flat; a phone follows the car in a taller window
  get aspect() {
    return typeof window !== "undefined" && window.innerWidth < NARROW ? 1.4 : 2.2;
  },
  legend: [
    { color: "teal", label: "where the two demonstrators drove (one per fork)" },
    { color: "warm", label: "learner's car, trail and planned chunk (dashed)" },
    { color: "red", label: "rock; a cross marks a failure" },
  ],

  draw(ctx, view) {
    const scene = view.scene;
    if (!scene || !scene.x) return;
    const st = view.state;
    ctx.save();
    const { map, k } = fitLane(view, scene, st?.car?.x);
    const [rx, ry] = drawLane(ctx, scene, map, k);
    label(ctx, "rock", rx, ry + Math.max(6, scene.rock.r * k) + 14, { fill: color("red"), size: 12, align: "center" });
    const method = st?.method || view.params?.method || "bc";
    const noise = typeof view.params?.noise === "number" ? view.params.noise : st?.noise;
    if (!st) {
      label(ctx, `${view.labels[method] || method}${typeof noise === "number" ? ` · noise ${noise.toFixed(3)}` : ""}`,
        12, 20, { weight: 600, size: 14 });
      return;
    }

    polyline(ctx, st.trail.map(map), { stroke: color("warm"), width: 2.5 });
    if (st.plan && st.plan.length) {
      const plan = st.plan.map(map);
      polyline(ctx, plan, { stroke: color("warm"), width: 2, dash: [5, 5] });
      dots(ctx, plan, { fill: color("warm"), r: 2.5 });
    }
    const pos = map([st.car.x, st.car.y]);
    drawCar(ctx, pos, st.car.heading, k);
    if (st.failure) cross(ctx, pos, Math.max(8, 0.3 * k));
    ctx.restore();

    // heads-up lines drawn over the lane's margin
    ctx.save();
    ctx.fillStyle = color("card", 0.85);
    ctx.fillRect(0, 0, view.width, 44);
    ctx.restore();
    label(ctx, `${view.labels[method] || method}${typeof noise === "number" ? ` · noise ${noise.toFixed(3)}` : ""}`,
      12, 20, { weight: 600, size: 14 });

    const where = st.failure ? FAILURES[st.failure] || st.failure
      : st.success ? "reached the end" : st.fork ? `took the ${st.fork} fork` : "driving";
    label(ctx, `step ${st.t} · ${where}`, 12, 38,
      { fill: st.failure ? color("red") : color("muted"), size: 12 });

    if (view.summary && (st.failure || st.success) && view.width >= NARROW) {
      const s = view.summary;
      const text = s.outcome === "success"
        ? `Made it by the ${s.fork || "?"} fork in ${s.steps} steps`
        : `${view.labels[s.method] || s.method} ${FAILURES[s.outcome] || s.outcome} after ${s.steps} steps`;
      banner(ctx, view, text, s.outcome === "success" ? color("ink") : color("red"));
    }
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    const end = st.failure ? ` · ${FAILURES[st.failure] || st.failure}` : st.success ? " · made it" : "";
    return `step ${st.t}${st.fork ? ` · ${st.fork} fork` : ""}${end}`;
  },

  evaluateTable(data, labels) {
    const pct = (v) => `${(100 * v).toFixed(1)} %`;
    const rows = Object.entries(data.methods || {}).map(([name, m]) => [
      labels[name] || name, pct(m.success_rate), pct(m.lane_departure_rate), pct(m.rock_hit_rate),
      pct(m.left_fraction), pct(m.right_fraction),
    ]);
    return {
      caption: `${data.episodes} episodes per method at noise ${data.noise} (seed ${data.seed}); ` +
        "every method meets the same skids",
      columns: ["", "made it", "left the lane", "hit the rock", "left fork", "right fork"],
      rows,
    };
  },
};
