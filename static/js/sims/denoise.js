// denoise (chapter 7): candidate actions start as pure noise and are denoised step by step
// into one of the two demonstrated peaks. Top panel: each candidate's path, with the
// denoising step running downward; bottom panel: the demo density (teal), the
// mean-regression action (blue) and where this batch's candidates are now (warm).

import { color, scale, axes, polyline, polygon, dots, label } from "../draw.js";

const X_RANGE = [-2, 2];          // candidates start as N(0, 1) noise, so look wider than [−1, 1]

function layout(view) {
  const padL = 60, padR = 16, padT = 28, gap = 44, padB = 48;
  const w = view.width - padL - padR;
  const avail = view.height - padT - gap - padB;
  const topH = Math.max(40, avail * 0.55);
  const botH = Math.max(30, avail - topH);
  return {
    top: { x: padL, y: padT, w, h: topH },
    bottom: { x: padL, y: padT + topH + gap, w, h: botH },
  };
}

/** The frames of the batch now on screen, oldest first. */
function batchFrames(view) {
  const st = view.state;
  if (!st) return [];
  return (view.frames || []).filter((f) => f.batch === st.batch);
}

const clampX = (v) => Math.max(X_RANGE[0], Math.min(X_RANGE[1], v));

export default {
  aspect: 1,
  legend: [
    { color: "teal", label: "demonstrated actions (density)" },
    { color: "blue", label: "mean-regression action" },
    { color: "warm", label: "diffusion candidates" },
  ],

  draw(ctx, view) {
    const { top, bottom } = layout(view);
    const scene = view.scene || {};
    const st = view.state;
    const x = scale(X_RANGE, [top.x, top.x + top.w]);
    const steps = st ? st.steps : 100;

    // ---- top: the paths, step 0 (pure noise) at the top, landed at the bottom ----
    const yStep = scale([0, steps], [top.y, top.y + top.h]);
    axes(ctx, top, x, yStep, {
      ylabel: "step", yticks: [0, Math.round(steps / 2), steps], xticks: [-2, -1, -0.6, 0, 0.6, 1, 2],
      xfmt: () => "",
    });
    // the demonstrated peaks as faint guides
    for (const m of scene.modes || []) {
      polyline(ctx, [[x(m), top.y], [x(m), top.y + top.h]], { stroke: color("teal"), width: 1, dash: [4, 4], alpha: 0.6 });
    }
    if (scene.mean_action !== undefined) {
      polyline(ctx, [[x(scene.mean_action), top.y], [x(scene.mean_action), top.y + top.h]],
        { stroke: color("blue"), width: 1.5, dash: [6, 4], alpha: 0.7 });
    }
    const frames = batchFrames(view);
    if (frames.length) {
      const n = frames[frames.length - 1].candidates.length;
      for (let i = 0; i < n; i++) {
        const pts = frames.filter((f) => f.candidates.length === n)
          .map((f) => [x(clampX(f.candidates[i])), yStep(f.step)]);
        polyline(ctx, pts, { stroke: color("warm"), width: 1.2, alpha: 0.4 });
      }
    }
    if (st) {
      dots(ctx, st.candidates.map((v) => [x(clampX(v)), yStep(st.step)]),
        { fill: color("warm"), r: 4, stroke: color("card") });
      const narrow = view.width < 480;
      const where = st.landed ? (narrow ? "landed" : `landed after ${st.steps} steps`) : `step ${st.step} / ${st.steps}`;
      label(ctx, `${view.labels[st.sampler] || st.sampler} · ${where}`, top.x, top.y - 10, { weight: 600 });
      if (!st.landed && !narrow) {
        label(ctx, `noise level √(1−ᾱ) = ${st.noise_level.toFixed(2)}`, top.x + top.w, top.y - 10,
          { fill: color("muted"), align: "right" });
      }
    }

    // ---- bottom: demo density, mean action, the candidates now ----
    const grid = scene.grid || [];
    const dens = scene.density || [];
    const dmax = Math.max(1e-9, ...dens);
    const yD = scale([0, dmax * 1.1], [bottom.y + bottom.h, bottom.y]);
    axes(ctx, bottom, x, yD, {
      xlabel: view.width < 480 ? "action (normalised steering)" : "action (normalised steering; peaks at ±18°)",
      yticks: [0],
      xticks: [-2, -1, -0.6, 0, 0.6, 1, 2], grid: false,
    });
    // outside the steering range: shaded
    ctx.save();
    ctx.fillStyle = color("line");
    ctx.globalAlpha = 0.35;
    ctx.fillRect(x(X_RANGE[0]), bottom.y, x(-1) - x(X_RANGE[0]), bottom.h);
    ctx.fillRect(x(1), bottom.y, x(X_RANGE[1]) - x(1), bottom.h);
    ctx.restore();
    if (grid.length) {
      const curve = grid.map((g, i) => [x(g), yD(dens[i])]);
      polygon(ctx, [[x(grid[0]), yD(0)], ...curve, [x(grid[grid.length - 1]), yD(0)]],
        { fill: color("teal", 0.25) });
      polyline(ctx, curve, { stroke: color("teal"), width: 2 });
    }
    if (scene.mean_action !== undefined) {
      const mx = x(scene.mean_action);
      polyline(ctx, [[mx, bottom.y], [mx, bottom.y + bottom.h]], { stroke: color("blue"), width: 3 });
      label(ctx, "mean regression", mx + 6, bottom.y + 14, { fill: color("blue"), weight: 600 });
    }
    if (st) {
      // stack landed candidates a little so overlapping ones stay visible
      const pts = st.candidates.map((v, i) => [x(clampX(v)), bottom.y + bottom.h - 6 - (i % 4) * 7]);
      dots(ctx, pts, { fill: color("warm"), r: 4, stroke: color("card") });
      const t = st.tally || {};
      if (t.total) {
        const text = view.width < 480 ? `so far: ${t.left} L · ${t.right} R · ${t.valley} valley`
          : `landed so far: ${t.left} left · ${t.right} right · ${t.valley} in the valley (of ${t.total})`;
        label(ctx, text,
          bottom.x, bottom.y - 10, { fill: color("muted") });
      }
    }
  },

  status(view) {
    const st = view.state;
    if (!st) return "";
    const t = st.tally || {};
    const phase = st.landed ? "landed" : `step ${st.step}/${st.steps}`;
    return `batch ${st.batch} · ${phase}` + (t.total ? ` · left ${t.left} · right ${t.right} · valley ${t.valley}` : "");
  },

  evaluateTable(data, labels) {
    const pct = (v) => `${(100 * v).toFixed(1)} %`;
    const rows = Object.entries(data.methods || {}).map(([k, m]) => [
      labels[k] || k, k === "mean" ? "—" : String(m.steps), pct(m.near_mode_fraction),
      pct(m.valley_fraction), pct(m.left_fraction), pct(m.right_fraction),
    ]);
    rows.unshift([`Your ${labels[data.sampler] || data.sampler}`, String(data.steps),
      pct(data.near_mode_fraction), pct(data.valley_fraction), pct(data.left_fraction),
      pct(data.right_fraction)]);
    return {
      caption: `${data.samples} samples each · near a peak: within 0.2 · valley: |a| < 0.2 · ` +
        "left / right: beyond the valley (the mean is neither) · same settings, same seed, same numbers",
      columns: ["", "steps", "near a peak", "valley", "left", "right"],
      rows,
    };
  },
};
