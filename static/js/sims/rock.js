// rock (chapter 3): cars drive left to right down a road toward a red rock. Teal: the
// demonstrated drives (half swerve left of the rock, half right). Warm: the cars driven by
// the chosen policy, their trails and the part of the current plan still to execute.

import { color, scale, polyline, dots, label } from "../draw.js";

function layout(view) {
  const padL = 56, padR = 16, padT = 26, padB = 40;
  return { x: padL, y: padT, w: view.width - padL - padR, h: view.height - padT - padB };
}

function roundRect(ctx, x, y, w, h, r) {
  ctx.beginPath();
  ctx.moveTo(x + r, y);
  ctx.arcTo(x + w, y, x + w, y + h, r);
  ctx.arcTo(x + w, y + h, x, y + h, r);
  ctx.arcTo(x, y + h, x, y, r);
  ctx.arcTo(x, y, x + w, y, r);
  ctx.closePath();
}

export default {
  aspect: 3 / 2,
  legend: [
    { color: "teal", label: "demonstrations (left and right)" },
    { color: "warm", label: "cars driven by the policy" },
    { color: "red", label: "rock" },
  ],

  draw(ctx, view) {
    const scene = view.scene || {};
    const r = layout(view);
    const steps = scene.steps || 48;
    const half = scene.road_half_width || 1;
    const sx = scale([0, steps], [r.x, r.x + r.w]);
    // lateral position: left of the driving direction (negative y) drawn at the top
    const sy = scale([-half * 1.08, half * 1.08], [r.y, r.y + r.h]);

    // road
    ctx.save();
    ctx.fillStyle = color("line");
    ctx.globalAlpha = 0.45;
    ctx.fillRect(sx(0), sy(-half), sx(steps) - sx(0), sy(half) - sy(-half));
    ctx.restore();
    polyline(ctx, [[sx(0), sy(-half)], [sx(steps), sy(-half)]], { stroke: color("muted"), width: 2 });
    polyline(ctx, [[sx(0), sy(half)], [sx(steps), sy(half)]], { stroke: color("muted"), width: 2 });
    polyline(ctx, [[sx(0), sy(0)], [sx(steps), sy(0)]], { stroke: color("muted"), width: 1, dash: [8, 8], alpha: 0.7 });

    // where the demonstrators start to disagree
    if (scene.fork_step !== undefined) {
      const fx = sx(scene.fork_step);
      polyline(ctx, [[fx, sy(-half)], [fx, sy(half)]], { stroke: color("muted"), width: 1, dash: [3, 5] });
      label(ctx, "demos split", fx + 4, sy(half) - 6, { fill: color("muted") });
    }

    // demonstrations
    for (const path of scene.demo_paths || []) {
      polyline(ctx, path.map((v, k) => [sx(k), sy(v)]), { stroke: color("teal"), width: 2, alpha: 0.55 });
    }

    // rock
    if (scene.rock) {
      const rk = scene.rock;
      const x0 = sx(rk.step - rk.half_length), x1 = sx(rk.step + rk.half_length);
      const y0 = sy(-rk.half_width), y1 = sy(rk.half_width);
      ctx.save();
      ctx.fillStyle = color("red");
      roundRect(ctx, x0, y0, x1 - x0, y1 - y0, Math.min(10, (x1 - x0) / 2));
      ctx.fill();
      ctx.restore();
      label(ctx, "rock", (x0 + x1) / 2, y0 - 6, { fill: color("red"), weight: 600, align: "center" });
    }

    // cars: trails from this run's frames, the rest of the current plan, the car itself
    const st = view.state;
    if (st) {
      const frames = (view.frames || []).filter((f) => f.y && f.y.length === st.y.length && f.step <= st.step);
      const at = st.at || st.y.map(() => st.step);
      for (let i = 0; i < st.y.length; i++) {
        const trail = frames.filter((f) => f.step <= at[i]).map((f) => [sx(f.step), sy(f.y[i])]);
        polyline(ctx, trail, { stroke: color("warm"), width: 2.5, alpha: 0.85 });
        const plan = (st.plan || [])[i] || [];
        if (plan.length && !st.crashed[i]) {
          const pts = [[sx(st.step), sy(st.y[i])], ...plan.map((v, k) => [sx(st.step + k + 1), sy(v)])];
          polyline(ctx, pts, { stroke: color("warm"), width: 1.5, dash: [4, 4], alpha: 0.8 });
        }
      }
      const live = st.y.map((v, i) => [sx(at[i]), sy(v), st.crashed[i]]);
      dots(ctx, live.filter((c) => !c[2]).map(([x, y]) => [x, y]), { fill: color("warm"), r: 6, stroke: color("card") });
      for (const [x, y, crashed] of live) {
        if (!crashed) continue;
        ctx.save();
        ctx.strokeStyle = color("ink");
        ctx.lineWidth = 2.5;
        ctx.beginPath();
        ctx.moveTo(x - 6, y - 6); ctx.lineTo(x + 6, y + 6);
        ctx.moveTo(x + 6, y - 6); ctx.lineTo(x - 6, y + 6);
        ctx.stroke();
        ctx.restore();
      }
      const crashed = st.crashed.filter(Boolean).length;
      const narrow = view.width < 480;
      const name = st.policy === "mean" ? (narrow ? "MSE" : "mean regression (MSE)")
        : (narrow ? "mixture" : "multimodal (mixture density net)");
      label(ctx, `${name} · step ${st.step}/${steps} · crashed ${crashed}/${st.y.length}`,
        r.x, r.y - 8, { weight: 600 });
    }

    // axes labels
    label(ctx, "distance down the road →", r.x + r.w / 2, r.y + r.h + 28, { align: "center", fill: color("ink"), weight: 600 });
    label(ctx, "left", r.x - 8, sy(-half * 0.6), { align: "right", baseline: "middle", fill: color("muted") });
    label(ctx, "right", r.x - 8, sy(half * 0.6), { align: "right", baseline: "middle", fill: color("muted") });
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    const crashed = st.crashed.filter(Boolean).length;
    return `step ${st.step} · ${st.y.length} cars · crashed ${crashed}`;
  },

  evaluateTable(data, labels) {
    const pct = (v) => `${(100 * v).toFixed(1)} %`;
    const rows = Object.entries(data.methods || {}).map(([k, m]) => [
      labels[k] || k, pct(m.crash_rate), pct(m.left_fraction), pct(m.right_fraction),
    ]);
    const [lo, hi] = data.demo_modes || [0, 0];
    const fmt = (v) => (v >= 0 ? "+" : "") + v.toFixed(2);
    return {
      caption: `${data.episodes} cars each. Steering at the rock: mean regression ${fmt(data.mean_action_at_rock)},` +
        ` the demos ${fmt(lo)} / ${fmt(hi)}`,
      columns: ["", "crashed", "left", "right"],
      rows,
    };
  },
};
