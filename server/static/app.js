// RSU back-office dashboard: polls the REST API and draws with plain SVG (no libraries).
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";
const POLL_MS = 1000;
const cards = new Map(); // rsu_id -> card element

function el(tag, attrs, parent) {
  const node = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
  if (parent) parent.appendChild(node);
  return node;
}

function fmtAge(s) {
  if (s === null || s === undefined) return "never";
  if (s < 60) return s.toFixed(1) + " s ago";
  if (s < 3600) return (s / 60).toFixed(1) + " min ago";
  return (s / 3600).toFixed(1) + " h ago";
}

function fmtTime(ts) {
  return new Date(ts * 1000).toISOString().replace("T", " ").slice(0, 23);
}

async function getJSON(url) {
  const r = await fetch(url, { cache: "no-store" });
  if (!r.ok) throw new Error(url + ": HTTP " + r.status);
  return r.json();
}

function cardFor(rsuId) {
  let card = cards.get(rsuId);
  if (!card) {
    card = document.getElementById("card-template").content.firstElementChild.cloneNode(true);
    card.dataset.rsuId = rsuId;
    card.querySelector(".card-title").textContent = rsuId;
    document.getElementById("cards").appendChild(card);
    cards.set(rsuId, card);
  }
  return card;
}

// Ids involved in warnings that are still valid (or at most 5 s old).
function warnedIds(live) {
  const ids = new Set();
  const latest = live.objects ? live.objects.ts : 0;
  for (const w of live.warnings || []) {
    const until = w.valid_until !== null && w.valid_until !== undefined ? w.valid_until : w.ts + 5;
    if (until >= latest) for (const id of w.objects) ids.add(id);
  }
  return ids;
}

function drawGround(svg, live) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  // Objects without a ground position (camera not calibrated yet) cannot be placed.
  const objs = (live.objects ? live.objects.objects : []).filter(
    (o) => o.x_m !== null && o.x_m !== undefined && o.y_m !== null && o.y_m !== undefined);
  const size = 400, pad = 24;
  // Square extent covering the camera (origin) and every object, rounded to 10 m.
  let ext = 20;
  for (const o of objs) ext = Math.max(ext, Math.abs(o.x_m) * 2 + 5, o.y_m + 5);
  ext = Math.ceil(ext / 10) * 10;
  const xmin = -ext / 2, ymin = -ext * 0.05;
  const scale = (size - 2 * pad) / ext;
  const px = (x) => pad + (x - xmin) * scale;
  const py = (y) => size - pad - (y - ymin) * scale;
  const step = ext > 200 ? 50 : ext > 80 ? 20 : 10;
  for (let x = Math.ceil(xmin / step) * step; x <= xmin + ext; x += step) {
    el("line", { class: "grid", x1: px(x), y1: py(ymin), x2: px(x), y2: py(ymin + ext) }, svg);
    el("text", { class: "axis-label", x: px(x) + 2, y: size - 6 }, svg).textContent = x + " m";
  }
  for (let y = Math.ceil(ymin / step) * step; y <= ymin + ext; y += step) {
    el("line", { class: "grid", x1: px(xmin), y1: py(y), x2: px(xmin + ext), y2: py(y) }, svg);
    el("text", { class: "axis-label", x: 2, y: py(y) - 2 }, svg).textContent = y + " m";
  }
  el("polygon", {
    class: "camera",
    points: `${px(0)},${py(0) - 8} ${px(0) - 6},${py(0) + 4} ${px(0) + 6},${py(0) + 4}`,
  }, svg);
  const warned = warnedIds(live);
  for (const o of objs) {
    const hot = warned.has(o.id);
    const cx = px(o.x_m), cy = py(o.y_m);
    const r = Math.max(3, Math.min(10, ((o.length_m || 4.5) / 2) * scale));
    if (o.heading_deg !== null && o.heading_deg !== undefined && o.speed_mps) {
      // Heading is clockwise from north; drawn relative to the ground frame's +y.
      const a = (o.heading_deg * Math.PI) / 180;
      const len = r + 6;
      el("line", {
        class: "heading" + (hot ? " warned" : ""),
        x1: cx, y1: cy, x2: cx + Math.sin(a) * len, y2: cy - Math.cos(a) * len,
      }, svg);
    }
    const c = el("circle", {
      class: "vehicle" + (hot ? " warned" : ""), cx, cy, r,
      "data-object-id": o.id, "data-class": o.class,
    }, svg);
    el("title", {}, c).textContent =
      `${o.class} #${o.id}: (${o.x_m.toFixed(1)}, ${o.y_m.toFixed(1)}) m` +
      (o.speed_mps !== null && o.speed_mps !== undefined ? `, ${o.speed_mps.toFixed(1)} m/s` : "");
  }
}

function drawConvergence(svg, caption, live) {
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const cal = live.calibration;
  if (!cal) { caption.textContent = "calibration: none yet"; return; }
  // The edge's own history (f per number of vehicles) if sent, else the versions seen here.
  let pts = (cal.history || []).filter((h) => h.f_px !== undefined && h.n_vehicles !== undefined)
    .map((h) => [h.n_vehicles, h.f_px]);
  if (pts.length < 2) {
    pts = (live.calibration_history || []).filter((h) => h.f_px !== null)
      .map((h, i) => [h.n_vehicles !== null ? h.n_vehicles : i, h.f_px]);
  }
  caption.textContent = `calibration v${cal.calib_version}: f = ${cal.f_px.toFixed(1)} px` +
    (cal.camera_height_m ? `, h = ${cal.camera_height_m.toFixed(2)} m` : "") +
    (cal.tilt_deg !== null && cal.tilt_deg !== undefined ? `, tilt ${cal.tilt_deg.toFixed(1)}°` : "") +
    (cal.n_vehicles !== null && cal.n_vehicles !== undefined ? `, ${cal.n_vehicles} vehicles` : "") +
    " — convergence of f (px) with vehicles";
  if (!pts.length) return;
  const w = 400, h = 200, pad = 30;
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  const x0 = Math.min(...xs), x1 = Math.max(...xs, x0 + 1);
  let y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (y1 - y0 < 1) { y0 -= 1; y1 += 1; }
  const px = (x) => pad + ((x - x0) / (x1 - x0)) * (w - 2 * pad);
  const py = (y) => h - pad - ((y - y0) / (y1 - y0)) * (h - 2 * pad);
  el("line", { class: "grid", x1: pad, y1: h - pad, x2: w - pad, y2: h - pad }, svg);
  el("line", { class: "grid", x1: pad, y1: pad, x2: pad, y2: h - pad }, svg);
  el("text", { class: "axis-label", x: pad, y: h - 8 }, svg).textContent = `${x0} vehicles`;
  el("text", { class: "axis-label", x: w - pad - 40, y: h - 8 }, svg).textContent = `${x1}`;
  el("text", { class: "axis-label", x: 2, y: py(y1) }, svg).textContent = y1.toFixed(0);
  el("text", { class: "axis-label", x: 2, y: py(y0) }, svg).textContent = y0.toFixed(0);
  el("polyline", { class: "curve", points: pts.map((p) => `${px(p[0])},${py(p[1])}`).join(" ") }, svg);
  for (const p of pts) el("circle", { class: "curve-point", cx: px(p[0]), cy: py(p[1]), r: 2.5 }, svg);
}

function renderRsuTable(rsus) {
  const body = document.getElementById("rsu-rows");
  body.textContent = "";
  if (!rsus.length) {
    body.innerHTML = '<tr><td colspan="7" class="muted">no RSU yet</td></tr>';
    return;
  }
  for (const r of rsus) {
    const tr = document.createElement("tr");
    tr.dataset.rsuId = r.rsu_id;
    const cells = [r.rsu_id, fmtAge(r.age_s), (r.message_rate_hz || 0).toFixed(1),
      (r.record_rate_hz || 0).toFixed(1), r.calib_version === null ? "–" : "v" + r.calib_version,
      r.loss ? r.loss.gaps : 0, r.loss ? r.loss.duplicates : 0];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
}

function renderWarnings(all) {
  const body = document.getElementById("warning-rows");
  body.textContent = "";
  all.sort((a, b) => b.ts - a.ts);
  if (!all.length) {
    body.innerHTML = '<tr><td colspan="7" class="muted">none</td></tr>';
    return;
  }
  for (const w of all.slice(0, 30)) {
    const tr = document.createElement("tr");
    tr.className = "warning-row " + w.severity;
    const cells = [fmtTime(w.ts), w.rsu_id, w.kind, w.severity, w.objects.join(", "),
      w.ttc_s === null ? "" : w.ttc_s.toFixed(2), w.pet_s === null ? "" : w.pet_s.toFixed(2)];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.appendChild(td);
    }
    body.appendChild(tr);
  }
}

async function refresh() {
  const status = document.getElementById("status");
  try {
    const doc = await getJSON("/api/v1/rsus");
    renderRsuTable(doc.rsus);
    const warnings = [];
    for (const r of doc.rsus) cardFor(r.rsu_id); // cards in the list's (sorted) order
    await Promise.all(doc.rsus.map(async (r) => {
      const live = await getJSON(`/api/v1/rsus/${encodeURIComponent(r.rsu_id)}/live`);
      const card = cardFor(r.rsu_id);
      drawGround(card.querySelector("svg.ground"), live);
      drawConvergence(card.querySelector("svg.convergence"), card.querySelector(".calib-caption"), live);
      for (const w of live.warnings) warnings.push(Object.assign({ rsu_id: r.rsu_id }, w));
    }));
    renderWarnings(warnings);
    status.textContent = `${doc.rsus.length} RSU(s), updated ${fmtTime(doc.now)} UTC`;
    document.body.dataset.ready = "1";
  } catch (err) {
    status.textContent = "error: " + err.message;
  }
}

refresh();
setInterval(refresh, POLL_MS);
