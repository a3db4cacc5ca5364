// Turning an `evaluate` result into tables: a sim module's own `evaluateTable(data, labels)`,
// or a generic flattening of nested dicts (a dict of dicts such as `methods` becomes a matrix
// with one row per method; everything else becomes name / value rows). Method names come from
// the sim's manifest (`labels`). Pure: data in, tables out.

import { humanize } from "./simstate.js";

export { humanize };

const SHARE = /(rate|fraction|accuracy|reduction|share|prob|probability)$/i;

/** One value formatted for a table cell; `key` decides whether a number is a share (%). */
export function formatValue(key, v) {
  if (v === null || v === undefined) return "—";
  if (typeof v === "boolean") return v ? "yes" : "no";
  if (typeof v === "number") {
    if (!Number.isFinite(v)) return String(v);
    if (SHARE.test(String(key)) && v >= 0 && v <= 1) return `${(v * 100).toFixed(1)} %`;
    if (Number.isInteger(v)) return String(v);
    const a = Math.abs(v);
    if (a !== 0 && (a < 1e-3 || a >= 1e6)) return v.toExponential(2);
    return String(+v.toPrecision(3));
  }
  if (Array.isArray(v)) {
    if (v.length === 0) return "—";
    if (v.length <= 6) return v.map((x) => formatValue(key, x)).join(", ");
    return `${v.length} values: ${formatValue(key, v[0])} → ${formatValue(key, v[v.length - 1])}`;
  }
  if (typeof v === "object") return JSON.stringify(v);
  return String(v);
}

const isDict = (v) => v !== null && typeof v === "object" && !Array.isArray(v);

function flatten(obj, prefix = "", out = {}) {
  for (const [k, v] of Object.entries(obj)) {
    const key = prefix ? `${prefix}.${k}` : k;
    if (isDict(v)) flatten(v, key, out);
    else out[key] = v;
  }
  return out;
}

/** Generic tables for any nested result dict: [{caption, columns, rows}]. */
export function genericTables(data, labels = {}) {
  const tables = [];
  const rest = {};
  for (const [k, v] of Object.entries(data || {})) {
    const entries = isDict(v) ? Object.entries(v) : [];
    if (entries.length && entries.every(([, inner]) => isDict(inner))) {
      const rowsFlat = entries.map(([name, inner]) => [name, flatten(inner)]);
      const cols = [...new Set(rowsFlat.flatMap(([, f]) => Object.keys(f)))];
      tables.push({
        caption: humanize(k),
        columns: ["", ...cols.map((c) => humanize(c))],
        rows: rowsFlat.map(([name, f]) => [humanize(name, labels), ...cols.map((c) => formatValue(c, f[c]))]),
        rowHeaders: true,
      });
    } else if (isDict(v)) {
      Object.assign(rest, flatten(v, k));
    } else {
      rest[k] = v;
    }
  }
  const keys = Object.keys(rest);
  if (keys.length) {
    tables.push({
      caption: tables.length ? "Other measurements" : "",
      columns: ["Measure", "Value"],
      rows: keys.map((k) => [humanize(k), formatValue(k.split(".").pop(), rest[k])]),
      rowHeaders: true,
    });
  }
  return tables;
}

/** The module's table(s) if it has `evaluateTable`, else the generic ones. */
export function evaluateTables(module, data, labels = {}) {
  if (module && typeof module.evaluateTable === "function") {
    const t = module.evaluateTable(data, labels);
    const list = Array.isArray(t) ? t : [t];
    return list.filter(Boolean).map((x) => ({ rowHeaders: true, caption: "", ...x }));
  }
  return genericTables(data, labels);
}

/** Build a <table> element for one table description. */
export function tableElement({ caption, columns, rows, rowHeaders }) {
  const table = document.createElement("table");
  table.className = "eval-table";
  if (caption) table.createCaption().textContent = caption;
  const thead = table.createTHead().insertRow();
  for (const c of columns) {
    const th = document.createElement("th");
    th.scope = "col";
    th.textContent = c;
    thead.appendChild(th);
  }
  const tbody = table.createTBody();
  for (const row of rows) {
    const tr = tbody.insertRow();
    row.forEach((cell, i) => {
      const td = document.createElement(i === 0 && rowHeaders ? "th" : "td");
      if (i === 0 && rowHeaders) td.scope = "row";
      td.textContent = typeof cell === "number" ? formatValue("", cell) : String(cell ?? "—");
      if (columns[i]) td.dataset.label = columns[i];   // a phone shows each row as a card of label: value
      tr.appendChild(td);
    });
  }
  return table;
}
