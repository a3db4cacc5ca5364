// Shared drawing helpers for the sim modules: the lecture's colours (from CSS variables),
// linear scales, axes, polylines, dots and a canvas legend. All pure: they draw what they are
// given onto the context and keep no state besides the colour cache.

const colorCache = new Map();

/**
 * color("teal") → the CSS variable --teal as a colour string; color("teal", 0.3) with alpha.
 * Names: teal, warm, red, blue, ink, muted, bg, card, line (and any other --name).
 */
export function color(name, alpha) {
  let c = colorCache.get(name);
  if (!c) {
    c = getComputedStyle(document.documentElement).getPropertyValue(`--${name}`).trim() || name;
    colorCache.set(name, c);
  }
  return alpha === undefined ? c : withAlpha(c, alpha);
}

/** A hex (#rgb / #rrggbb) colour with an alpha, as rgba(); other strings are returned as is. */
export function withAlpha(c, alpha) {
  const m = /^#([0-9a-f]{3}|[0-9a-f]{6})$/i.exec(c);
  if (!m) return c;
  let h = m[1];
  if (h.length === 3) h = h.split("").map((x) => x + x).join("");
  const n = parseInt(h, 16);
  return `rgba(${(n >> 16) & 255}, ${(n >> 8) & 255}, ${n & 255}, ${alpha})`;
}

export const FONT = '12px system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", "Noto Sans", "DejaVu Sans", Arial, sans-serif';
export function font(px = 12, weight = 400) {
  return `${weight} ${px}px system-ui, -apple-system, "Segoe UI", Roboto, "Helvetica Neue", "Noto Sans", "DejaVu Sans", Arial, sans-serif`;
}

/** A linear map from [d0, d1] to [r0, r1]; `.invert(y)` maps back. */
export function scale([d0, d1], [r0, r1]) {
  const k = d1 === d0 ? 0 : (r1 - r0) / (d1 - d0);
  const f = (x) => r0 + (x - d0) * k;
  f.invert = (y) => (k === 0 ? d0 : d0 + (y - r0) / k);
  f.domain = [d0, d1];
  f.range = [r0, r1];
  return f;
}

/** Fill the whole canvas with the card colour (or `fill`). */
export function clear(ctx, view, fill = color("card")) {
  ctx.save();
  ctx.fillStyle = fill;
  ctx.fillRect(0, 0, view.width, view.height);
  ctx.restore();
}

/** About `count` round tick values covering [lo, hi]. */
export function ticks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || 10 * mag;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) {
    out.push(Math.abs(v) < step * 1e-9 ? 0 : +v.toPrecision(12));
  }
  return out;
}

/** A compact label for a tick value. */
export function fmtTick(v) {
  if (v === 0) return "0";
  const a = Math.abs(v);
  if (a >= 1e4 || a < 1e-3) return v.toExponential(0);
  return String(+v.toPrecision(4));
}

/**
 * Draw axes for a plot area. `rect` = {x, y, w, h} (CSS px), `x`/`y` = scale() functions
 * mapping data to pixels; options: xlabel, ylabel, xticks, yticks (arrays), grid (bool),
 * xfmt/yfmt (value → label).
 */
export function axes(ctx, rect, x, y, opts = {}) {
  const { xlabel = "", ylabel = "", grid = true, xfmt = fmtTick, yfmt = fmtTick } = opts;
  const xt = opts.xticks || ticks(Math.min(...x.domain), Math.max(...x.domain));
  const yt = opts.yticks || ticks(Math.min(...y.domain), Math.max(...y.domain));
  ctx.save();
  ctx.font = font(12);
  ctx.lineWidth = 1;
  if (grid) {
    ctx.strokeStyle = color("line");
    ctx.beginPath();
    for (const v of yt) { const py = Math.round(y(v)) + 0.5; ctx.moveTo(rect.x, py); ctx.lineTo(rect.x + rect.w, py); }
    for (const v of xt) { const px = Math.round(x(v)) + 0.5; ctx.moveTo(px, rect.y); ctx.lineTo(px, rect.y + rect.h); }
    ctx.stroke();
  }
  ctx.strokeStyle = color("muted");
  ctx.beginPath();
  ctx.moveTo(rect.x + 0.5, rect.y);
  ctx.lineTo(rect.x + 0.5, rect.y + rect.h + 0.5);
  ctx.lineTo(rect.x + rect.w, rect.y + rect.h + 0.5);
  ctx.stroke();
  ctx.fillStyle = color("muted");
  ctx.textAlign = "center";
  ctx.textBaseline = "top";
  for (const v of xt) ctx.fillText(xfmt(v), x(v), rect.y + rect.h + 5);
  ctx.textAlign = "right";
  ctx.textBaseline = "middle";
  for (const v of yt) ctx.fillText(yfmt(v), rect.x - 6, y(v));
  ctx.fillStyle = color("ink");
  ctx.font = font(12, 600);
  if (xlabel) {
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    ctx.fillText(xlabel, rect.x + rect.w / 2, rect.y + rect.h + 36);
  }
  if (ylabel) {
    ctx.translate(rect.x - 40, rect.y + rect.h / 2);
    ctx.rotate(-Math.PI / 2);
    ctx.textAlign = "center";
    ctx.textBaseline = "bottom";
    ctx.fillText(ylabel, 0, 0);
  }
  ctx.restore();
}

/** Stroke a polyline through `pts` ([[x, y], ...] in pixels). */
export function polyline(ctx, pts, { stroke = color("ink"), width = 2, dash = null, alpha = 1, close = false } = {}) {
  if (!pts || pts.length < 2) return;
  ctx.save();
  ctx.globalAlpha = alpha;
  ctx.strokeStyle = stroke;
  ctx.lineWidth = width;
  ctx.lineJoin = "round";
  ctx.lineCap = "round";
  if (dash) ctx.setLineDash(dash);
  ctx.beginPath();
  ctx.moveTo(pts[0][0], pts[0][1]);
  for (let i = 1; i < pts.length; i++) ctx.lineTo(pts[i][0], pts[i][1]);
  if (close) ctx.closePath();
  ctx.stroke();
  ctx.restore();
}

/** Fill a polygon through `pts` ([[x, y], ...] in pixels). */
export function polygon(ctx, pts, { fill = color("teal", 0.2) } = {}) {
  if (!pts || pts.length < 3) return;
  ctx.save();
  ctx.fillStyle = fill;
  ctx.beginPath();
  ctx.moveTo(pts[0][0], pts[0][1]);
  for (let i = 1; i < pts.length; i++) ctx.lineTo(pts[i][0], pts[i][1]);
  ctx.closePath();
  ctx.fill();
  ctx.restore();
}

/** Draw filled dots at `pts` ([[x, y], ...] in pixels). */
export function dots(ctx, pts, { fill = color("ink"), r = 3, stroke = null, alpha = 1 } = {}) {
  if (!pts || !pts.length) return;
  ctx.save();
  ctx.globalAlpha = alpha;
  ctx.fillStyle = fill;
  if (stroke) { ctx.strokeStyle = stroke; ctx.lineWidth = 1; }
  for (const [x, y] of pts) {
    ctx.beginPath();
    ctx.arc(x, y, r, 0, 2 * Math.PI);
    ctx.fill();
    if (stroke) ctx.stroke();
  }
  ctx.restore();
}

/** A text label; options: color, size, weight, align, baseline. */
export function label(ctx, text, x, y, { fill = color("ink"), size = 12, weight = 400, align = "left", baseline = "alphabetic" } = {}) {
  ctx.save();
  ctx.font = font(size, weight);
  ctx.fillStyle = fill;
  ctx.textAlign = align;
  ctx.textBaseline = baseline;
  ctx.fillText(text, x, y);
  ctx.restore();
}

/**
 * A legend drawn on the canvas at (x, y): items = [{color, label, kind: "line"|"dot"|"box"}].
 * Returns the height used. (The widget also shows the module's `legend` as HTML.)
 */
export function legend(ctx, items, x, y, { size = 12, gap = 16 } = {}) {
  ctx.save();
  ctx.font = font(size);
  ctx.textBaseline = "middle";
  let cx = x;
  for (const item of items) {
    const c = color(item.color);
    ctx.fillStyle = c;
    ctx.strokeStyle = c;
    if (item.kind === "line") {
      ctx.lineWidth = 2.5;
      ctx.beginPath(); ctx.moveTo(cx, y); ctx.lineTo(cx + 16, y); ctx.stroke();
    } else if (item.kind === "dot") {
      ctx.beginPath(); ctx.arc(cx + 8, y, 4, 0, 2 * Math.PI); ctx.fill();
    } else {
      ctx.fillRect(cx + 2, y - 6, 12, 12);
    }
    ctx.fillStyle = color("ink");
    ctx.fillText(item.label, cx + 22, y);
    cx += 22 + ctx.measureText(item.label).width + gap;
  }
  ctx.restore();
  return size + 6;
}

/** A top-down car: a warm box of `len` × `wid` px centred at (px, py), nose along `heading`
 *  (radians, counter-clockwise; canvas y points down), with a dark windscreen at the nose. */
export function car(ctx, [px, py], heading, len, wid) {
  ctx.save();
  ctx.translate(px, py);
  ctx.rotate(-heading);
  ctx.fillStyle = color("warm");
  ctx.strokeStyle = color("ink");
  ctx.lineWidth = 1.5;
  ctx.beginPath();
  ctx.rect(-len / 2, -wid / 2, len, wid);
  ctx.fill();
  ctx.stroke();
  ctx.fillStyle = color("ink");
  ctx.fillRect(len / 2 - len * 0.3, -wid / 2 + 2, len * 0.12, wid - 4);
  ctx.restore();
}

/** A red × of half-size `r` at (x, y): where a car failed. */
export function cross(ctx, [x, y], r) {
  ctx.save();
  ctx.strokeStyle = color("red");
  ctx.lineWidth = 3;
  ctx.beginPath();
  ctx.moveTo(x - r, y - r); ctx.lineTo(x + r, y + r);
  ctx.moveTo(x + r, y - r); ctx.lineTo(x - r, y + r);
  ctx.stroke();
  ctx.restore();
}
