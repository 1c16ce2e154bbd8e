// lubtwin live view. Plain JavaScript, no build step, no library, nothing from the network.
//
// Reads the API beside the page (../v1/...): the line (tracks, curves), its lubricators, and
// the server-sent event stream /v1/lines/<line>/live (status, field, summary events). Fields
// come as float32 little-endian in base64, exactly as on the bus. Redraws are throttled: a
// replay at high speed updates the plots a few times per second, never queues them.
"use strict";

(() => {
  const API_ROOT = new URL("../", window.location.href);
  const api = (path) => new URL(path, API_ROOT).toString();
  const RAILS = ["left", "right"];
  const COLORS = { left: "#0072b2", right: "#d55e00" };
  // mu where no flange touches the rail (the field's contact_spans leave it out): what a
  // flange would meet there, drawn grey so "dry in contact" reads apart from "no contact"
  const NO_CONTACT = "#a3abb5";
  // the adhesion plot's minimum lines: what starting traction and full-service braking need
  const TRACTION = "#6a3d9a";
  const BRAKING = "#b3261e";
  const DRAW_EVERY_MS = 150;
  const TABLE_EVERY_MS = 400;
  const STREAM_INTERVAL_MS = 250;
  const SHARP_RADIUS_M = 1000;

  // Everything the page knows; window.lubtwin for tests and the curious.
  const state = {
    line: null, // LinePublic
    lubricators: [], // LubricatorPublic[]
    fields: {}, // "T1/left" -> {mu, lubricant_mg, adhesion_mu: Float32Array, seq, dx, contact: [[a, b)]}
    summary: null,
    seq: null,
    eventTimeNs: null,
    lastMessageAt: 0,
    messages: 0,
    draws: 0,
    zoom: {}, // track -> [x0, x1] (m)
    dirtyTracks: new Set(),
    tableDirty: false,
    headerDirty: false,
    whatif: null, // the last WhatIfResponse
    optimise: null, // {job: OptimiseJobPublic, applied: OptimiseApplied | null}
    stream: null,
    connection: "connecting",
  };
  window.lubtwin = {
    state,
    stats(track) {
      const out = { seq: null, muMin: {}, lubMaxMg: {}, contactSegments: {}, adhesionMin: {} };
      for (const rail of RAILS) {
        const f = state.fields[`${track}/${rail}`];
        if (!f || !f.mu) continue;
        out.seq = Math.max(out.seq ?? -1, f.seq);
        out.contactSegments[rail] = (f.contact || []).reduce((n, [a, b]) => n + b - a, 0);
        out.muMin[rail] = Math.min(...f.mu);
        out.lubMaxMg[rail] = f.lubricant_mg ? Math.max(...f.lubricant_mg) : null;
        out.adhesionMin[rail] = f.adhesion_mu ? Math.min(...f.adhesion_mu) : null;
      }
      return out;
    },
    // the colours on a track's adhesion plot at chainage x (m) and mu value, as muPixel
    adhesionPixel(track, x, mu) {
      const card = document.getElementById(`track-${track}`);
      const plot = card?.adhesionPlot;
      if (!plot) return null;
      const box = plot.layout[0];
      const [lo, hi] = [box.panel.yMin, box.panel.yMax];
      const y = box.top + box.height - ((mu - lo) / (hi - lo)) * box.height;
      const dpr = window.devicePixelRatio || 1;
      const ctx = $("canvas.adhesion", card).getContext("2d");
      const d = ctx.getImageData(Math.round(plot.xOf(x) * dpr), Math.round(y * dpr) - 1, 1, 3).data;
      return [0, 4, 8].map((k) => `${d[k]},${d[k + 1]},${d[k + 2]}`);
    },
    // the colours drawn on a track's mu panel at chainage x (m) and mu value, "r,g,b", the
    // device pixel there and one above and below (lines are antialiased)
    muPixel(track, x, mu) {
      const card = document.getElementById(`track-${track}`);
      const plot = card?.plot;
      if (!plot) return null;
      const box = plot.layout[0];
      const [lo, hi] = [box.panel.yMin, box.panel.yMax];
      const y = box.top + box.height - ((mu - lo) / (hi - lo)) * box.height;
      const dpr = window.devicePixelRatio || 1;
      const ctx = $("canvas", card).getContext("2d");
      const d = ctx.getImageData(Math.round(plot.xOf(x) * dpr), Math.round(y * dpr) - 1, 1, 3).data;
      return [0, 4, 8].map((k) => `${d[k]},${d[k + 1]},${d[k + 2]}`);
    },
  };

  const $ = (sel, root = document) => root.querySelector(sel);
  const el = (tag, attrs = {}, ...children) => {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === undefined || v === null || v === false) continue;
      if (k === "class") node.className = v;
      else if (k === "text") node.textContent = v;
      else if (k === "style") node.style.cssText = v; // CSSOM: allowed by the page's CSP
      else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
      else node.setAttribute(k, v === true ? "" : v);
    }
    for (const c of children) if (c !== null && c !== undefined) node.append(c);
    return node;
  };
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const fmt = (x, digits = 1) =>
    x === null || x === undefined || Number.isNaN(x) ? "–"
      : Number(x).toLocaleString("en-US", { minimumFractionDigits: digits, maximumFractionDigits: digits });
  const km = (m) => (m >= 1000 ? `${fmt(m / 1000, m % 1000 ? 2 : 0)} km` : `${fmt(m, 0)} m`);

  // Ids in natural order, as the figures (services/tools/figures.natural_key): C2 before C11,
  // T1-C4-1 before T1-C10-1.
  const NATURAL = new Intl.Collator("en", { numeric: true, sensitivity: "base" });
  const byNatural = (key) => (a, b) => NATURAL.compare(key(a), key(b));

  async function getJSON(path, options) {
    const response = await fetch(api(path), options);
    let body = null;
    try { body = await response.json(); } catch (_) { /* not JSON */ }
    if (!response.ok) {
      const message = body?.error?.message || body?.reason || `${response.status} ${response.statusText}`;
      const error = new Error(message);
      error.status = response.status;
      error.body = body;
      throw error;
    }
    return body;
  }

  // ----- time ----------------------------------------------------------------------------
  let timeFormat = null;
  function formatEventTime(ns) {
    if (!ns) return "–";
    if (!timeFormat) {
      try {
        timeFormat = new Intl.DateTimeFormat("en-GB", {
          timeZone: state.line?.time_zone || "UTC", year: "numeric", month: "short", day: "2-digit",
          hour: "2-digit", minute: "2-digit", second: "2-digit", timeZoneName: "short",
        });
      } catch (_) {
        timeFormat = new Intl.DateTimeFormat("en-GB", { dateStyle: "medium", timeStyle: "long" });
      }
    }
    return timeFormat.format(new Date(ns / 1e6));
  }

  // ----- header --------------------------------------------------------------------------
  function setConnection(kind, reason) {
    state.connection = kind;
    const badge = $("#conn");
    badge.className = `badge ${kind}`;
    badge.textContent = kind;
    const note = $("#conn-reason");
    note.hidden = !reason;
    note.textContent = reason || "";
  }

  function renderHeader() {
    $("#seq").textContent = state.seq === null ? "–" : `#${state.seq}`;
    $("#event-time").textContent = formatEventTime(state.eventTimeNs);
    const c = state.summary?.counters;
    if (c) {
      $("#passages").textContent = c.passages_applied.toLocaleString("en-US");
      const extra = [];
      if (c.rejected) extra.push(`${c.rejected} rejected`);
      if (c.duplicates) extra.push(`${c.duplicates} duplicate`);
      if (c.late_dispenses + c.late_passages) extra.push(`${c.late_dispenses + c.late_passages} late`);
      $("#events").textContent = `${c.accepted.toLocaleString("en-US")} accepted${extra.length ? ", " + extra.join(", ") : ""}`;
    }
  }

  function tickAge() {
    if (!state.lastMessageAt) return;
    const s = Math.round((Date.now() - state.lastMessageAt) / 1000);
    $("#age").textContent = s < 2 ? "just now" : s < 120 ? `${s} s ago` : `${Math.round(s / 60)} min ago`;
  }

  function noteSeq(seq, eventTimeNs) {
    if (state.seq === null || seq >= state.seq) {
      state.seq = seq;
      state.eventTimeNs = eventTimeNs;
    }
    state.lastMessageAt = Date.now();
    state.messages += 1;
    state.headerDirty = true;
  }

  // ----- the stream ----------------------------------------------------------------------
  function decodeFloat32(b64) {
    const bin = atob(b64);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    const view = new DataView(bytes.buffer);
    const out = new Float32Array(bytes.length / 4);
    for (let i = 0; i < out.length; i++) out[i] = view.getFloat32(4 * i, true);
    return out;
  }

  function onField(message) {
    const key = `${message.track}/${message.rail}`;
    const field = (state.fields[key] ||= { seq: -1, seqs: {} });
    if ((field.seqs[message.quantity] ?? -1) > message.seq) return; // older than what we have
    field.seqs[message.quantity] = message.seq;
    field[message.quantity] = decodeFloat32(message.values);
    field.dx = message.segment_length_m;
    field.first = message.first_chainage_m;
    // the flange's spans; an adhesion field's span is the whole rail (the tread)
    if (message.contact_spans && message.quantity !== "adhesion_mu") field.contact = message.contact_spans;
    field.seq = Math.max(field.seq, message.seq);
    state.dirtyTracks.add(message.track);
    noteSeq(message.seq, message.event_time_ns);
  }

  function onSummary(summary) {
    if (state.summary && summary.seq < state.summary.seq) return;
    state.summary = summary;
    state.tableDirty = true;
    noteSeq(summary.seq, summary.event_time_ns);
    for (const track of Object.keys(summary.tracks)) state.dirtyTracks.add(track); // lubricator health
    noteReadingsSummary(summary);
  }

  function connect() {
    const url = api(`v1/lines/${encodeURIComponent(state.line.id)}/live?interval_ms=${STREAM_INTERVAL_MS}`);
    $("#stream-url").textContent = new URL(url).pathname + new URL(url).search;
    const source = new EventSource(url);
    state.stream = source;
    source.addEventListener("status", (ev) => {
      const status = JSON.parse(ev.data);
      setConnection(status.state, status.reason);
    });
    source.addEventListener("field", (ev) => onField(JSON.parse(ev.data)));
    source.addEventListener("summary", (ev) => onSummary(JSON.parse(ev.data)));
    source.addEventListener("error", () => {
      if (source.readyState === EventSource.CLOSED) {
        setConnection("offline", "the stream was refused or closed; retrying in 2 s");
        setTimeout(() => { if (state.stream === source) connect(); }, 2000);
      } else {
        setConnection("reconnecting", "lost the stream; the browser reconnects by itself");
      }
    });
  }

  // ----- plots ---------------------------------------------------------------------------
  const PLOT = { left: 58, right: 14, top: 30, gap: 22, bottom: 28 };

  function niceStep(span, target) {
    const raw = span / Math.max(1, target);
    const p = 10 ** Math.floor(Math.log10(raw));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * p >= raw) return m * p;
    return 10 * p;
  }

  function niceMax(value) {
    if (!(value > 0)) return 1;
    const p = 10 ** Math.floor(Math.log10(value));
    for (const m of [1, 1.5, 2, 3, 4, 5, 6, 8, 10]) if (m * p >= value) return m * p;
    return 10 * p;
  }

  // Draw stacked panels sharing a chainage axis. spec: {x0, x1, panels: [{height, yMin, yMax,
  // ticks, label, format, series: [{values, dx, first, color, width, dash}]}], bands, markers}
  function drawPlot(canvas, spec) {
    const dpr = window.devicePixelRatio || 1;
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    if (width === 0 || height === 0) return null;
    if (canvas.width !== Math.round(width * dpr) || canvas.height !== Math.round(height * dpr)) {
      canvas.width = Math.round(width * dpr);
      canvas.height = Math.round(height * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, width, height);
    ctx.font = "11px system-ui, sans-serif";
    const px0 = PLOT.left;
    const pxW = Math.max(10, width - PLOT.left - PLOT.right);
    const { x0, x1 } = spec;
    const xOf = (x) => px0 + ((x - x0) / (x1 - x0)) * pxW;
    const fixed = spec.panels.reduce((s, p) => s + (p.height || 0), 0);
    const flexible = spec.panels.filter((p) => !p.height).length;
    const room = height - PLOT.top - PLOT.bottom - PLOT.gap * (spec.panels.length - 1) - fixed;
    let y = PLOT.top;
    const layout = spec.panels.map((panel) => {
      const h = panel.height || room / Math.max(1, flexible);
      const box = { panel, top: y, height: h };
      y += h + PLOT.gap;
      return box;
    });
    const plotBottom = layout[layout.length - 1].top + layout[layout.length - 1].height;

    // curve bands over every panel
    for (const band of spec.bands || []) {
      if (band.end < x0 || band.start > x1) continue;
      const a = Math.max(px0, xOf(band.start));
      const b = Math.min(px0 + pxW, xOf(band.end));
      ctx.fillStyle = band.sharp ? "rgba(214, 154, 31, 0.20)" : "rgba(120, 128, 140, 0.10)";
      for (const box of layout) ctx.fillRect(a, box.top, b - a, box.height);
      ctx.fillStyle = band.edge;
      ctx.fillRect(a, layout[0].top, b - a, 3); // the outer rail's colour along the top
      if (b - a > ctx.measureText(band.label).width + 4) {
        ctx.fillStyle = "#3b4452";
        ctx.textAlign = "center";
        ctx.fillText(band.label, (a + b) / 2, layout[0].top - 15);
      }
    }

    for (const box of layout) {
      const { panel, top, height: h } = box;
      const yOf = (v) => top + h - ((v - panel.yMin) / (panel.yMax - panel.yMin)) * h;
      ctx.strokeStyle = "#e3e6ea";
      ctx.fillStyle = "#5f6b7a";
      ctx.lineWidth = 1;
      ctx.textAlign = "right";
      ctx.textBaseline = "middle";
      for (const t of panel.ticks) {
        const ty = Math.round(yOf(t)) + 0.5;
        ctx.beginPath();
        ctx.moveTo(px0, ty);
        ctx.lineTo(px0 + pxW, ty);
        ctx.stroke();
        ctx.fillText(panel.format(t), px0 - 6, ty);
      }
      ctx.save();
      ctx.translate(13, top + h / 2);
      ctx.rotate(-Math.PI / 2);
      ctx.textAlign = "center";
      ctx.fillStyle = "#3b4452";
      ctx.fillText(panel.label, 0, 0);
      ctx.restore();
      ctx.strokeStyle = "#b8c0cc";
      ctx.strokeRect(px0 + 0.5, top + 0.5, pxW - 1, h - 1);

      ctx.save();
      ctx.beginPath();
      ctx.rect(px0, top, pxW, h);
      ctx.clip();
      for (const s of panel.series) (s.band ? drawBand : drawSeries)(ctx, s, x0, x1, px0, pxW, yOf);
      ctx.restore();
    }

    // lubricators: triangles on top of the first panel
    for (const m of spec.markers || []) {
      if (m.x < x0 || m.x > x1) continue;
      const mx = xOf(m.x);
      const my = layout[0].top;
      ctx.fillStyle = m.color;
      ctx.beginPath();
      ctx.moveTo(mx - 5, my - 10);
      ctx.lineTo(mx + 5, my - 10);
      ctx.lineTo(mx, my - 1);
      ctx.closePath();
      ctx.fill();
    }

    // chainage axis
    ctx.fillStyle = "#5f6b7a";
    ctx.strokeStyle = "#b8c0cc";
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    const step = niceStep(x1 - x0, Math.max(2, Math.floor(pxW / 90)));
    for (let t = Math.ceil(x0 / step) * step; t <= x1 + 1e-9; t += step) {
      const tx = Math.round(xOf(t)) + 0.5;
      ctx.beginPath();
      ctx.moveTo(tx, plotBottom);
      ctx.lineTo(tx, plotBottom + 4);
      ctx.stroke();
      ctx.fillText(t >= 1000 || step >= 1000 ? `${fmt(t / 1000, step < 1000 ? 1 : 0)} km` : `${fmt(t, 0)} m`, tx, plotBottom + 6);
    }
    return { xOf, px0, pxW, layout, toX: (px) => x0 + ((px - px0) / pxW) * (x1 - x0) };
  }

  // One series, min/max per pixel column where several segments share one.
  function drawSeries(ctx, s, x0, x1, px0, pxW, yOf) {
    const v = s.values;
    if (!v || !v.length) return;
    const dx = s.dx;
    const first = s.first || 0;
    const i0 = Math.max(0, Math.floor((x0 - first) / dx));
    const i1 = Math.min(v.length, Math.ceil((x1 - first) / dx));
    if (i1 <= i0) return;
    ctx.strokeStyle = s.color;
    ctx.lineWidth = s.width || 1.5;
    ctx.setLineDash(s.dash || []);
    ctx.lineJoin = "round";
    ctx.beginPath();
    const perPx = (i1 - i0) / pxW;
    if (perPx <= 1.5) {
      for (let i = i0; i < i1; i++) {
        const x = px0 + ((first + (i + 0.5) * dx - x0) / (x1 - x0)) * pxW;
        if (i === i0) ctx.moveTo(x, yOf(v[i]));
        else ctx.lineTo(x, yOf(v[i]));
      }
    } else {
      let started = false;
      for (let p = 0; p < pxW; p++) {
        const a = i0 + Math.floor(p * perPx);
        const b = Math.min(i1, i0 + Math.floor((p + 1) * perPx));
        let lo = Infinity;
        let hi = -Infinity;
        for (let i = a; i < b; i++) {
          const value = v[i];
          if (value < lo) lo = value;
          if (value > hi) hi = value;
        }
        if (lo === Infinity) continue;
        const x = px0 + p + 0.5;
        if (!started) { ctx.moveTo(x, yOf(hi)); started = true; } else ctx.lineTo(x, yOf(hi));
        if (hi !== lo) ctx.lineTo(x, yOf(lo));
      }
    }
    ctx.stroke();
    ctx.setLineDash([]);
  }

  // ----- the ensemble's spread of mu: a shaded p10..p90 band under the mu curves ---------
  // With the assimilation ensemble on, the state API's JSON fields carry mu_p10 and mu_p90
  // (docs/model.md, section 10). A rail's band is fetched when its mu is newer than the band,
  // at most every SPREAD_EVERY_MS; a line without an ensemble answers without them: no band.
  // spreadBands() gives a track's bands as series of the mu panel; drawBand() fills one.
  const SPREAD_EVERY_MS = 3000;
  const spreads = {}; // "T1/left" -> {seq, lo, hi, dx, first, busy, at}

  function spreadBands(trackId) {
    const bands = [];
    for (const rail of RAILS) {
      const key = `${trackId}/${rail}`;
      const f = state.fields[key];
      const band = (spreads[key] ||= { seq: -1, busy: false, at: 0 });
      const now = performance.now();
      if (f && f.seq > band.seq && !band.busy && now - band.at >= SPREAD_EVERY_MS) {
        band.busy = true;
        band.at = now;
        const path = `v1/lines/${encodeURIComponent(state.line.id)}/state/fields/` +
          `${encodeURIComponent(trackId)}/${rail}`;
        getJSON(path).then((body) => {
          band.seq = body.seq;
          if (body.mu_p10 && body.mu_p90) {
            Object.assign(band, { lo: Float32Array.from(body.mu_p10), hi: Float32Array.from(body.mu_p90),
                                  dx: body.segment_length_m, first: body.first_chainage_m });
          }
          // the members' top of rail: the same band of adhesion mu, on the adhesion plot
          if (body.adhesion_mu_p10 && body.adhesion_mu_p90) {
            Object.assign(band, { torLo: Float32Array.from(body.adhesion_mu_p10),
                                  torHi: Float32Array.from(body.adhesion_mu_p90) });
          }
          state.dirtyTracks.add(trackId);
        }).catch(() => { /* the next field tries again */ }).finally(() => { band.busy = false; });
      }
      if (band.lo) {
        bands.push({ band: true, lo: band.lo, hi: band.hi, dx: band.dx, first: band.first,
                     fill: rail === "left" ? "rgba(0, 114, 178, 0.16)" : "rgba(213, 94, 0, 0.14)" });
      }
    }
    return bands;
  }

  // The adhesion plot's bands: the members' p10..p90 of top-of-rail mu (fetched by spreadBands).
  function adhesionSpreadBands(trackId) {
    const bands = [];
    for (const rail of RAILS) {
      const band = spreads[`${trackId}/${rail}`];
      if (band && band.torLo) {
        bands.push({ band: true, lo: band.torLo, hi: band.torHi, dx: band.dx, first: band.first,
                     fill: rail === "left" ? "rgba(0, 114, 178, 0.16)" : "rgba(213, 94, 0, 0.14)" });
      }
    }
    return bands;
  }

  // The band between s.lo and s.hi, per pixel column its lowest lo and highest hi.
  function drawBand(ctx, s, x0, x1, px0, pxW, yOf) {
    const n = s.lo.length;
    const i0 = Math.max(0, Math.floor((x0 - (s.first || 0)) / s.dx));
    const i1 = Math.min(n, Math.ceil((x1 - (s.first || 0)) / s.dx));
    if (i1 <= i0) return;
    const columns = Math.max(1, Math.min(Math.round(pxW), i1 - i0));
    const top = [];
    const bottom = [];
    for (let c = 0; c < columns; c++) {
      const a = i0 + Math.floor((c * (i1 - i0)) / columns);
      const b = Math.max(a + 1, i0 + Math.floor(((c + 1) * (i1 - i0)) / columns));
      let lo = Infinity;
      let hi = -Infinity;
      for (let i = a; i < b; i++) { lo = Math.min(lo, s.lo[i]); hi = Math.max(hi, s.hi[i]); }
      const x = px0 + (((s.first || 0) + ((a + b) / 2) * s.dx - x0) / (x1 - x0)) * pxW;
      top.push([x, yOf(hi)]);
      bottom.push([x, yOf(lo)]);
    }
    ctx.fillStyle = s.fill;
    ctx.beginPath();
    top.forEach(([x, y], k) => (k ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    for (let k = bottom.length - 1; k >= 0; k--) ctx.lineTo(bottom[k][0], bottom[k][1]);
    ctx.closePath();
    ctx.fill();
  }

  function trackInfo(trackId) {
    return state.line.tracks.find((t) => t.id === trackId);
  }

  function curveBands(track) {
    return track.curves.map((c) => ({
      start: c.start_m, end: c.end_m, label: c.id, sharp: c.radius_m < SHARP_RADIUS_M,
      edge: COLORS[c.outer_rail],
    }));
  }

  function lubricatorColor(lub) {
    const health = state.summary?.lubricators?.[lub.id] || lub.health;
    if (!lub.enabled) return "#9aa3ad";
    if (health && (health.low_level || !["ok", "no trains yet"].includes(health.status))) return "#b3261e";
    return "#1b7f3b";
  }

  function lubricatorMarkers(trackId) {
    return state.lubricators
      .filter((l) => l.track === trackId)
      .map((l) => ({ x: l.chainage_m, color: lubricatorColor(l), lub: l }));
  }

  // The line's own friction bounds (LinePublic.mu_lub, mu_dry): a line with another mu_dry
  // gets its own scale.
  function muBounds() {
    return [state.line.mu_lub, state.line.mu_dry];
  }

  function muPanel(series) {
    const [lo, hi] = muBounds();
    const pad = 0.06 * (hi - lo);
    const step = hi - lo > 0.2 ? 0.1 : 0.05;
    const ticks = [];
    for (let t = Math.ceil((lo - pad) / step) * step; t <= hi + pad; t += step) ticks.push(+t.toFixed(2));
    return {
      label: `μ (${state.line.units.mu})`, yMin: lo - pad, yMax: hi + pad, ticks,
      format: (t) => t.toFixed(2), series,
    };
  }

  // A rail's mu as series: grey everywhere, then its own colour over the contact spans (a
  // field without spans, from before they existed, is drawn all in its colour).
  function contactSeries(f, color, width) {
    if (!f.contact) return [{ values: f.mu, dx: f.dx, first: f.first, color, width }];
    const series = [{ values: f.mu, dx: f.dx, first: f.first, color: NO_CONTACT, width }];
    for (const [a, b] of f.contact) {
      series.push({ values: f.mu.subarray(a, b), dx: f.dx, first: (f.first || 0) + a * f.dx, color, width });
    }
    return series;
  }

  function drawTrack(trackId) {
    const track = trackInfo(trackId);
    const card = document.getElementById(`track-${trackId}`);
    if (!track || !card) return;
    const canvas = $("canvas", card);
    const [x0, x1] = state.zoom[trackId] || [0, track.length_m];
    const muSeries = [];
    const lubSeries = [];
    let lubMax = 0;
    let seq = -1;
    for (const rail of RAILS) {
      const f = state.fields[`${trackId}/${rail}`];
      if (!f) continue;
      seq = Math.max(seq, f.seq);
      const width = rail === "left" ? 2.6 : 1.4; // the left rail shows under the right one
      if (f.mu) muSeries.push(...contactSeries(f, COLORS[rail], width));
      if (f.lubricant_mg) {
        lubSeries.push({ values: f.lubricant_mg, dx: f.dx, first: f.first, color: COLORS[rail], width });
        const i0 = Math.max(0, Math.floor(x0 / f.dx));
        const i1 = Math.min(f.lubricant_mg.length, Math.ceil(x1 / f.dx));
        for (let i = i0; i < i1; i++) if (f.lubricant_mg[i] > lubMax) lubMax = f.lubricant_mg[i];
      }
    }
    muSeries.unshift(...spreadBands(trackId)); // under the curves (the ensemble's p10..p90)
    const yMax = niceMax(lubMax * 1.05);
    drawAdhesion(track, card, x0, x1);
    const plot = drawPlot(canvas, {
      x0, x1, bands: curveBands(track), markers: lubricatorMarkers(trackId),
      panels: [
        muPanel(muSeries),
        {
          label: `grease (mg/${fmt(track.segment_length_m, track.segment_length_m % 1 ? 1 : 0)} m)`,
          height: 78, yMin: 0, yMax, ticks: [0, yMax / 2, yMax],
          format: (t) => (yMax >= 10 ? fmt(t, 0) : fmt(t, 1)), series: lubSeries,
        },
      ],
    });
    if (!plot) return;
    card.plot = plot;
    canvas.dataset.seq = String(seq);
    canvas.dataset.draws = String((Number(canvas.dataset.draws) || 0) + 1);
    state.draws += 1;
    const meta = $(".track-seq", card);
    meta.textContent = seq >= 0 ? `fields of state #${seq}` : "no field yet";
  }

  // The line's top-of-rail bounds and alarm minima (LinePublic.tor_mu_fm, tor_mu_dry, alarms).
  function adhesionBounds() {
    const a = state.line.alarms || {};
    const lo = Math.min(state.line.tor_mu_fm ?? 0.35, a.braking_mu ?? 0.09, a.traction_mu ?? 0.15);
    return [lo, state.line.tor_mu_dry ?? 0.53];
  }

  // Top-of-rail mu of both rails, with the traction and braking minimum lines (dashed).
  function drawAdhesion(track, card, x0, x1) {
    const canvas = $("canvas.adhesion", card);
    const series = [];
    let seq = -1;
    for (const rail of RAILS) {
      const f = state.fields[`${track.id}/${rail}`];
      if (!f || !f.adhesion_mu) continue;
      seq = Math.max(seq, f.seqs.adhesion_mu ?? -1);
      const width = rail === "left" ? 2.6 : 1.4;
      series.push({ values: f.adhesion_mu, dx: f.dx, first: f.first, color: COLORS[rail], width });
    }
    series.unshift(...adhesionSpreadBands(track.id)); // under the curves (members' p10..p90)
    const alarms = state.line.alarms;
    const n = Math.max(2, Math.ceil(track.length_m / track.segment_length_m));
    const level = (mu, color) => ({
      values: new Float32Array(n).fill(mu), dx: track.segment_length_m, first: 0, color, width: 1.2, dash: [6, 4],
    });
    if (alarms && alarms.enabled !== false) {
      series.unshift(level(alarms.traction_mu, TRACTION), level(alarms.braking_mu, BRAKING));
    }
    const [lo, hi] = adhesionBounds();
    const pad = 0.06 * (hi - lo);
    const ticks = [];
    for (let t = Math.ceil((lo - pad) / 0.1) * 0.1; t <= hi + pad; t += 0.1) ticks.push(+t.toFixed(2));
    const plot = drawPlot(canvas, {
      x0, x1, bands: curveBands(track), markers: lubricatorMarkers(track.id),
      panels: [{
        label: "top-of-rail μ (-)", yMin: lo - pad, yMax: hi + pad, ticks,
        format: (t) => t.toFixed(2), series,
      }],
    });
    if (!plot) return;
    card.adhesionPlot = plot;
    canvas.dataset.seq = String(seq);
  }

  function buildTrack(track) {
    const sharp = track.curves.filter((c) => c.radius_m < SHARP_RADIUS_M).length;
    const card = el("article", { class: "track", id: `track-${track.id}` },
      el("header", { class: "track-head" },
        el("h2", { text: `Track ${track.id}` }),
        el("span", {
          class: "track-meta",
          text: `${km(track.length_m)} · ${track.curves.length} curves (${sharp} under ${SHARP_RADIUS_M} m) · ${track.lubricators.length} lubricators`,
        }),
        el("span", { class: "legend" },
          el("span", {}, el("i", { class: "left" }), "left rail"),
          el("span", {}, el("i", { class: "right" }), "right rail"),
          el("span", {}, el("i", { class: "no-contact" }), "μ with no flange contact"),
          el("span", {}, el("i", { class: "curve" }), "curve (top edge: outer rail)"),
          el("span", {}, el("i", { class: "lub" }), "lubricator"),
          el("span", {}, el("i", { class: "traction" }), "traction minimum"),
          el("span", {}, el("i", { class: "braking" }), "braking minimum")),
        el("span", { class: "hint track-seq", text: "no field yet" }),
        el("button", { type: "button", class: "link reset", hidden: true, text: "reset zoom" })),
      el("div", { class: "plot" },
        el("canvas", { "data-track": track.id, "aria-label": `mu and grease along track ${track.id}` }),
        el("div", { class: "selection", hidden: true }),
        el("div", { class: "tooltip", hidden: true })),
      el("div", { class: "plot" },
        el("canvas", {
          class: "adhesion", "data-adhesion-track": track.id,
          "aria-label": `top-of-rail mu along track ${track.id}, with the traction and braking minima`,
        })));
    $("#tracks").append(card);
    attachPlotInteraction(card, track, () => drawTrack(track.id));
  }

  // Hover read-out and drag-to-zoom (double-click or "reset zoom" to go back).
  function attachPlotInteraction(card, track, redraw, valuesAt) {
    const canvas = $("canvas", card);
    const tip = $(".tooltip", card);
    const selection = $(".selection", card);
    const reset = $(".reset", card);
    let dragFrom = null;
    const inside = (px) => card.plot && px >= card.plot.px0 && px <= card.plot.px0 + card.plot.pxW;
    const setZoom = (range) => {
      if (range) state.zoom[track.id] = range;
      else delete state.zoom[track.id];
      if (reset) reset.hidden = !range;
      redraw();
    };
    canvas.addEventListener("mousedown", (ev) => { if (inside(ev.offsetX)) dragFrom = ev.offsetX; });
    window.addEventListener("mouseup", (ev) => {
      if (dragFrom === null) return;
      const rect = canvas.getBoundingClientRect();
      const to = Math.min(Math.max(ev.clientX - rect.left, card.plot.px0), card.plot.px0 + card.plot.pxW);
      selection.hidden = true;
      if (Math.abs(to - dragFrom) > 6) {
        const a = card.plot.toX(Math.min(dragFrom, to));
        const b = card.plot.toX(Math.max(dragFrom, to));
        if (b - a >= 5 * track.segment_length_m) setZoom([a, b]);
      }
      dragFrom = null;
    });
    canvas.addEventListener("dblclick", () => setZoom(null));
    if (reset) reset.addEventListener("click", () => setZoom(null));
    canvas.addEventListener("mouseleave", () => { tip.hidden = true; });
    canvas.addEventListener("mousemove", (ev) => {
      if (!card.plot) return;
      if (dragFrom !== null) {
        selection.hidden = false;
        selection.style.left = `${Math.min(dragFrom, ev.offsetX)}px`;
        selection.style.width = `${Math.abs(ev.offsetX - dragFrom)}px`;
      }
      if (!inside(ev.offsetX)) { tip.hidden = true; return; }
      const x = card.plot.toX(ev.offsetX);
      const lines = [el("b", { text: `${fmt(x, 0)} m` })];
      const curve = track.curves.find((c) => x >= c.start_m && x <= c.end_m);
      if (curve) lines.push(`curve ${curve.id}, R ${fmt(curve.radius_m, 0)} m, outer rail ${curve.outer_rail}`);
      lines.push(...(valuesAt ? valuesAt(x) : liveValuesAt(track, x)));
      const lub = state.lubricators.find((l) => l.track === (track.lubTrack || track.id) && Math.abs(card.plot.xOf(l.chainage_m) - ev.offsetX) < 6);
      if (lub) lines.push(`lubricator ${lub.id} (${lub.enabled ? "on" : "off"}, ${fmt(lub.dose_g, 2)} g)`);
      // text nodes only: ids from the server are never parsed as HTML
      tip.replaceChildren(...lines.flatMap((line, i) => (i ? [el("br"), line] : [line])));
      tip.hidden = false;
      const left = ev.offsetX + 14;
      tip.style.left = `${Math.min(left, canvas.clientWidth - tip.offsetWidth - 4)}px`;
      tip.style.top = `${Math.max(0, ev.offsetY - 10)}px`;
    });
  }

  function liveValuesAt(track, x) {
    const lines = [];
    for (const rail of RAILS) {
      const f = state.fields[`${track.id}/${rail}`];
      if (!f || !f.mu) continue;
      const i = Math.min(f.mu.length - 1, Math.max(0, Math.floor((x - (f.first || 0)) / f.dx)));
      const grease = f.lubricant_mg ? `, grease ${fmt(f.lubricant_mg[i], 2)} mg` : "";
      const top = f.adhesion_mu ? `, top of rail μ ${f.adhesion_mu[i].toFixed(3)}` : "";
      const touched = !f.contact || f.contact.some(([a, b]) => a <= i && i < b);
      const note = touched ? "" : " (no flange contact)";
      const name = el("span", { style: `color:${rail === "left" ? "#8fd0ff" : "#ffb27a"}`, text: rail });
      lines.push(el("span", {}, name, `: μ ${f.mu[i].toFixed(3)}${grease}${note}${top}`));
    }
    return lines;
  }

  // ----- curve table ---------------------------------------------------------------------
  function muCell(mu) {
    // from lubricated (green) to dry (red)
    const [lo, hi] = muBounds();
    const t = Math.min(1, Math.max(0, (mu - lo) / (hi - lo)));
    const hue = 130 - 125 * t;
    return el("span", { class: "mu", style: `background:hsl(${hue} 65% 88%)`, text: mu.toFixed(3) });
  }

  function regime(name, dry) {
    const span = el("span", { class: `regime ${name}`, text: name });
    return dry && dry !== name ? el("span", {}, span, ` (${dry})`) : span;
  }

  function renderCurves() {
    const tbody = $("#curves tbody");
    const only = $("#curves-track").value;
    const sharp = $("#curves-sharp").checked;
    const rows = [];
    if (state.summary) {
      const tracks = Object.entries(state.summary.tracks).sort(byNatural(([id]) => id));
      for (const [trackId, figures] of tracks) {
        if (only && trackId !== only) continue;
        for (const c of figures.curves.slice().sort(byNatural((x) => x.curve))) {
          if (sharp && c.radius_m >= SHARP_RADIUS_M) continue;
          const length = c.end_m - c.start_m;
          const share = length > 0 ? Math.min(1, c.lubricated_length_m / length) : 0;
          rows.push(el("tr", { "data-curve": `${trackId}/${c.curve}` },
            el("td", { text: trackId }),
            el("td", { class: "text", text: c.curve }),
            el("td", { text: fmt(c.radius_m, 0) }),
            el("td", { class: `text rail-${c.outer_rail}`, text: c.outer_rail }),
            el("td", {}, muCell(c.mu_min), " ", muCell(c.mu_mean), " ", muCell(c.mu_max)),
            el("td", {}, `${fmt(c.lubricated_length_m, 0)} / ${fmt(length, 0)} m`,
              el("span", { class: "bar" }, el("b", { style: `width:${(share * 100).toFixed(1)}%` }))),
            el("td", { text: fmt(c.on_rail_mg / 1000, 2) }),
            el("td", { text: fmt(c.energy_j / 1000, 1) }),
            el("td", { class: c.energy_saving_j > 0 ? "better" : "", text: fmt(c.energy_saving_j / 1000, 1) }),
            el("td", { class: "text" }, regime(c.wear_regime, c.dry_wear_regime))));
        }
      }
    }
    if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 10, class: "text hint", text: state.summary ? "no curve matches" : "waiting for the first summary…" })));
    tbody.replaceChildren(...rows);
  }

  // ----- lubricator table ------------------------------------------------------------------
  function controllerText(c) {
    if (!c) return "–";
    if (c.type === "pulses") return `${c.pulses} × ${fmt(c.pulse_volume_cm3, 1)} cm³ every ${c.every_n_trains} train${c.every_n_trains > 1 ? "s" : ""}`;
    if (c.type === "per_wheel") return `per wheel${c.every_n_trains ? `, every ${c.every_n_trains} trains` : ""}`;
    return c.type;
  }

  // a change is desired until the unit's gateway reports it applied it; the model runs the
  // reported settings meanwhile
  function desiredCell(settings) {
    const desired = settings?.desired;
    if (!desired) return el("td", { class: "text desired", text: "as reported" });
    const what = desired.enabled ? controllerText(desired.controller) : "disabled";
    const waiting = settings.unconfirmed ? "not confirmed" : "pending";
    return el("td", {
      class: `text desired ${settings.unconfirmed ? "status-bad" : ""}`,
      title: `command ${desired.command_id}: ${settings.pending} desired setting(s) not yet reported by the unit`,
      text: `${waiting}: ${what}`,
    });
  }

  function renderLubricators() {
    const ordered = state.lubricators.slice().sort(byNatural((l) => l.id));
    const rows = ordered.map((l) => {
      const health = state.summary?.lubricators?.[l.id] || l.health;
      const ok = health.status === "ok" || health.status === "no trains yet";
      return el("tr", {},
        el("td", { class: "text", text: l.id }),
        el("td", { text: l.track }),
        el("td", { text: fmt(l.chainage_m, 0) }),
        el("td", { class: "text", text: l.rails.join(", ") }),
        el("td", { class: "text", text: l.enabled ? controllerText(l.controller) : "disabled" }),
        el("td", { text: fmt(l.dose_g, 2) }),
        el("td", { class: health.low_level ? "status-bad" : "", text: fmt(health.reservoir_kg, 2) }),
        el("td", { class: `text ${ok ? "status-ok" : "status-bad"}`, text: health.status }),
        desiredCell(state.summary?.settings?.[l.id] || l.settings));
    });
    $("#lubricators tbody").replaceChildren(...rows);
  }

  function renderBalance() {
    const b = state.summary?.balance;
    const rows = [];
    if (!b) {
      rows.push(el("tr", {}, el("td", { colspan: 2, class: "text hint", text: "waiting for the first summary…" })));
    } else {
      const line = (label, grams) => el("tr", {}, el("td", { class: "text", text: label }), el("td", { text: fmt(grams, 1) }));
      rows.push(line("opening", b.opening_g), line("dispensed", b.dispensed_g), line("consumed", b.consumed_g),
        line("on the rails", b.on_rails_g), line("on the fleet's wheels", b.on_wheels_g));
      for (const [cause, grams] of Object.entries(b.lost_g).sort()) rows.push(line(`lost: ${cause.replaceAll("_", " ")}`, grams));
      rows.push(line("residual", b.residual_g));
    }
    $("#balance tbody").replaceChildren(...rows);
  }

  // per rail its upstream stretch, then every lubricator's zone (docs/model.md "Per zone")
  function renderZoneBalance() {
    const rows = [];
    const tracks = state.summary ? Object.entries(state.summary.tracks).sort(byNatural(([id]) => id)) : [];
    for (const [trackId, figures] of tracks) {
      for (const z of figures.balances || []) {
        rows.push(el("tr", { "data-zone": `${trackId}/${z.rail}/${z.lubricator || "upstream"}` },
          el("td", { class: `text rail-${z.rail}`, text: `${trackId} ${z.rail} ${z.lubricator || "upstream"}` }),
          el("td", { text: `${fmt(z.start_m, 0)}–${fmt(z.end_m, 0)}` }),
          el("td", { text: fmt(z.dispensed_g, 1) }),
          el("td", { text: fmt(z.carried_in_g, 1) }),
          el("td", { text: fmt(z.consumed_g, 1) }),
          el("td", { text: fmt(z.on_rail_g, 1) }),
          el("td", { text: fmt(z.lost_total_g, 1) }),
          el("td", { text: fmt(z.carried_out_g, 1) }),
          el("td", { text: fmt(z.residual_g, 1) })));
      }
    }
    if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 9, class: "text hint", text: "waiting for the first summary…" })));
    $("#zone-balance tbody").replaceChildren(...rows);
  }

  // ----- what-if ---------------------------------------------------------------------------
  function lubricatorOptions(selected) {
    const select = el("select", { class: "wi-lub", "aria-label": "lubricator" });
    for (const track of state.line.tracks.slice().sort(byNatural((t) => t.id))) {
      const group = el("optgroup", { label: `track ${track.id}` });
      for (const l of state.lubricators.filter((x) => x.track === track.id).sort(byNatural((x) => x.id))) {
        group.append(el("option", { value: l.id, selected: l.id === selected, text: `${l.id} (${fmt(l.chainage_m, 0)} m)` }));
      }
      select.append(group);
    }
    return select;
  }

  function addOverrideRow(lubId, enabled = "") {
    const row = el("tr", {},
      el("td", {}, lubricatorOptions(lubId)),
      el("td", {}, el("select", { class: "wi-enabled", "aria-label": "on or off" },
        el("option", { value: "", text: "as set", selected: enabled === "" }),
        el("option", { value: "on", text: "on", selected: enabled === "on" }),
        el("option", { value: "off", text: "off", selected: enabled === "off" }))),
      el("td", {}, el("input", { type: "number", class: "wi-dose", min: "0.01", max: "100", step: "any", "aria-label": "dose g" })),
      el("td", {}, el("input", { type: "number", class: "wi-pulses", min: "1", max: "50", step: "1", "aria-label": "pulses" })),
      el("td", {}, el("input", { type: "number", class: "wi-every", min: "1", max: "1000", step: "1", "aria-label": "every N trains" })),
      el("td", {}, el("button", { type: "button", class: "link", title: "remove", text: "✕", onclick: () => row.remove() })));
    const placeholders = () => {
      const l = state.lubricators.find((x) => x.id === $(".wi-lub", row).value);
      if (!l) return;
      $(".wi-dose", row).placeholder = fmt(l.dose_g, 2);
      $(".wi-pulses", row).placeholder = l.controller.pulses ?? "–";
      $(".wi-pulses", row).disabled = l.controller.type !== "pulses";
      $(".wi-every", row).placeholder = l.controller.every_n_trains ?? "1";
    };
    $(".wi-lub", row).addEventListener("change", placeholders);
    placeholders();
    $("#wi-overrides tbody").append(row);
  }

  function whatifRequest() {
    const count = Number($("#wi-count").value);
    const unit = $("#wi-unit").value;
    const body = {
      horizon: unit === "hours" ? { type: "hours", hours: count } : { type: "trains", trains: Math.round(count) },
      overrides: {},
      include_fields: $("#wi-fields").checked,
    };
    const tracks = $("#wi-tracks").value;
    if (tracks) body.tracks = [tracks];
    for (const row of document.querySelectorAll("#wi-overrides tbody tr")) {
      const change = {};
      const enabled = $(".wi-enabled", row).value;
      if (enabled) change.enabled = enabled === "on";
      const number = (sel) => ($(sel, row).value === "" || $(sel, row).disabled ? null : Number($(sel, row).value));
      if (number(".wi-dose") !== null) change.dose_g = number(".wi-dose");
      if (number(".wi-pulses") !== null) change.pulses = number(".wi-pulses");
      if (number(".wi-every") !== null) change.every_n_trains = number(".wi-every");
      if (Object.keys(change).length) {
        const id = $(".wi-lub", row).value;
        body.overrides[id] = { ...(body.overrides[id] || {}), ...change };
      }
    }
    return body;
  }

  async function runWhatif(ev) {
    ev.preventDefault();
    const button = $("#wi-run");
    const status = $("#wi-status");
    const out = $("#whatif-result");
    button.disabled = true;
    status.textContent = "running…";
    const body = whatifRequest();
    try {
      const answer = await getJSON(`v1/lines/${encodeURIComponent(state.line.id)}/whatif`, {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body),
      });
      state.whatif = answer;
      status.textContent = `done in ${fmt(answer.elapsed_ms, 0)} ms${answer.baseline_cached ? " (baseline cached)" : ""}`;
      renderWhatif(answer, body);
    } catch (error) {
      status.textContent = "";
      const fields = (error.body?.error?.fields || []).map((f) => `\n• ${f.loc.join(".")}: ${f.message}`).join("");
      out.replaceChildren(el("div", { class: "error", text: `${error.message}${fields}` }));
    } finally {
      button.disabled = false;
    }
  }

  function deltaCell(base, scen, digits, higherIsBetter) {
    const d = scen - base;
    const cls = Math.abs(d) < 10 ** -digits / 2 ? "" : (d > 0) === higherIsBetter ? "better" : "worse";
    return el("td", { class: cls, text: `${d > 0 ? "+" : ""}${fmt(d, digits)}` });
  }

  function renderWhatif(answer, request) {
    const out = $("#whatif-result");
    const h = answer.horizon;
    const perTrack = Object.entries(h.per_track).map(([t, n]) => `${t}: ${n}`).join(", ");
    const changed = Object.keys(request.overrides);
    const children = [
      el("p", { class: "meta", text:
        `On state #${answer.seq}: ${h.passages} passages (${perTrack}) from ${formatEventTime(h.start_time_ns)}` +
        `${h.start_source === "next_service_day" ? " (next service day)" : ""} to ${formatEventTime(h.end_time_ns)}. ` +
        `Scenario: ${changed.length ? changed.map((id) => `${id} ${JSON.stringify(request.overrides[id]).replace(/[{}"]/g, "").replace(/,/g, ", ")}`).join("; ") : "no override (same as baseline)"}; ` +
        `re-run on ${answer.rerun_tracks.length ? answer.rerun_tracks.join(", ") : "no track"}.` }),
    ];

    // totals: rows baseline, scenario, difference
    const T = answer.totals;
    const metrics = [
      ["grease dispensed (g)", (x) => x.grease_g, 1, false],
      ["consumed (g)", (x) => x.consumed_g, 1, false],
      ["friction energy (MJ)", (x) => x.energy_j / 1e6, 2, false],
      ["saving vs dry (MJ)", (x) => x.energy_saving_j / 1e6, 2, true],
    ];
    children.push(el("h3", { text: "Totals" }), el("table", { class: "data", id: "wi-totals" },
      el("thead", {}, el("tr", {}, el("th", { text: "" }), ...metrics.map(([name]) => el("th", { text: name })))),
      el("tbody", {},
        el("tr", { class: "baseline" }, el("td", { text: "baseline" }), ...metrics.map(([, f, d]) => el("td", { text: fmt(f(T.baseline), d) }))),
        el("tr", { class: "scenario" }, el("td", { text: "scenario" }), ...metrics.map(([, f, d]) => el("td", { text: fmt(f(T.scenario), d) }))),
        el("tr", { class: "delta" }, el("td", { text: "difference" }), ...metrics.map(([, f, d, up]) => deltaCell(f(T.baseline), f(T.scenario), d, up))))));

    // curves the scenario changes (or the first sharp ones), baseline and scenario rows
    const tables = [];
    const plots = [];
    const differs = (c) => ["lubricated_length_m", "mu_mean_horizon", "grease_g", "on_rail_g", "energy_j"]
      .some((k) => Math.abs(c.scenario[k] - c.baseline[k]) > 1e-9 * Math.max(1, Math.abs(c.baseline[k])));
    const curves = answer.curves.filter((c) => c.changed && differs(c));
    const shown = (curves.length ? curves : answer.curves.filter((c) => c.radius_m < SHARP_RADIUS_M).slice(0, 6))
      .sort(byNatural((c) => `${c.track} ${c.curve}`));
    const curveMetrics = [
      ["lubricated (m)", (x) => x.lubricated_length_m, 0, true],
      ["mean μ over horizon", (x) => x.mu_mean_horizon, 3, false],
      ["grease (g)", (x) => x.grease_g, 1, false],
      ["on rail (g)", (x) => x.on_rail_g, 2, false],
      ["saving (MJ)", (x) => x.energy_saving_j / 1e6, 2, true],
    ];
    const curveRows = [];
    for (const c of shown) {
      const head = `${c.track} ${c.curve}`;
      curveRows.push(
        el("tr", { class: "baseline", "data-curve": `${c.track}/${c.curve}` },
          el("td", { class: "text", rowspan: 2 }, el("b", { text: head }), el("br"), el("span", { class: "hint", text: `R ${fmt(c.radius_m, 0)} m · ${c.lubricators.join(", ") || "no lubricator"}` })),
          el("td", { class: "text", text: "baseline" }),
          ...curveMetrics.map(([, f, d]) => el("td", { text: fmt(f(c.baseline), d) })),
          el("td", { class: "text" }, regime(c.baseline.wear_regime))),
        el("tr", { class: "scenario", "data-curve": `${c.track}/${c.curve}` },
          el("td", { class: "text", text: "scenario" }),
          ...curveMetrics.map(([, f, d, up]) => {
            const cell = deltaCell(f(c.baseline), f(c.scenario), d, up);
            cell.textContent = fmt(f(c.scenario), d);
            return cell;
          }),
          el("td", { class: "text" }, regime(c.scenario.wear_regime))));
    }
    tables.push(el("h3", { text: curves.length ? "Curves the scenario changes" : "Curves (the scenario changes none)" }),
      el("div", { class: "table-wrap" }, el("table", { class: "data", id: "wi-curves" },
        el("thead", {}, el("tr", {}, el("th", { class: "text", text: "curve" }), el("th", { class: "text", text: "" }),
          ...curveMetrics.map(([name]) => el("th", { text: name })), el("th", { class: "text", text: "wear" }))),
        el("tbody", {}, ...curveRows))));

    // overridden lubricators
    const lubs = answer.lubricators.filter((l) => l.overridden).sort(byNatural((l) => l.id));
    if (lubs.length) {
      const rows = [];
      for (const l of lubs) {
        for (const side of ["baseline", "scenario"]) {
          const x = l[side];
          rows.push(el("tr", { class: side },
            el("td", { class: "text", text: side === "baseline" ? l.id : "" }),
            el("td", { class: "text", text: side }),
            el("td", { class: "text", text: x.enabled ? controllerText(x.controller) : "off" }),
            el("td", { text: String(x.shots) }),
            el("td", { text: fmt(x.grease_g, 1) }),
            el("td", { text: fmt(x.reservoir_kg, 3) }),
            el("td", { text: fmt(x.zone_lubricated_length_m, 0) })));
        }
      }
      tables.push(el("h3", { text: "Lubricators overridden" }), el("table", { class: "data", id: "wi-lubricators" },
        el("thead", {}, el("tr", {}, ...["lubricator", "", "settings", "shots", "grease (g)", "reservoir (kg)", "zone lubricated (m)"].map((t, i) => el("th", { class: i < 3 ? "text" : "", text: t })))),
        el("tbody", {}, ...rows)));
    }

    // mu at the end of the horizon, baseline dashed and scenario solid, on re-run tracks
    for (const trackId of answer.rerun_tracks) {
      const fields = (answer.fields || []).filter((f) => f.track === trackId);
      if (!fields.length) continue;
      const track = trackInfo(trackId);
      const card = el("div", { class: "plot" },
        el("canvas", { class: "small", "data-whatif-track": trackId }),
        el("div", { class: "selection", hidden: true }),
        el("div", { class: "tooltip", hidden: true }));
      plots.push(el("h3", {}, `μ along ${trackId} at the end of the horizon `,
        el("span", { class: "legend" }, el("span", {}, el("i", { class: "left", style: "background:repeating-linear-gradient(90deg,#0072b2 0 4px,transparent 4px 7px)" }), "baseline (dashed)"),
          el("span", {}, el("i", { class: "left" }), "scenario (solid)"),
          el("span", {}, "Δμ = scenario − baseline"))), card);
      const series = [];
      const deltas = [];
      let deltaMax = 0;
      for (const f of fields) {
        const common = { dx: f.segment_length_m, first: f.first_chainage_m, color: COLORS[f.rail] };
        const base = Float32Array.from(f.baseline_mu);
        const scen = Float32Array.from(f.scenario_mu);
        const delta = scen.map((v, i) => v - base[i]);
        for (const d of delta) deltaMax = Math.max(deltaMax, Math.abs(d));
        const rail = { mu: base, dx: common.dx, first: common.first, contact: f.contact_spans };
        for (const s of contactSeries(rail, common.color, 1.2)) series.push({ ...s, dash: [4, 3] });
        for (const s of contactSeries({ ...rail, mu: scen }, common.color, 1.6)) series.push(s);
        deltas.push({ ...common, values: delta, width: 1.4 });
      }
      const span = niceMax(Math.max(deltaMax, 0.01) * 1.05);
      const deltaPanel = {
        label: "Δμ", height: 70, yMin: -span, yMax: span, ticks: [-span, 0, span],
        format: (t) => (t > 0 ? "+" : "") + t.toFixed(2), series: deltas,
      };
      const redraw = () => {
        const [x0, x1] = state.zoom[`whatif-${trackId}`] || [0, track.length_m];
        card.plot = drawPlot($("canvas", card), {
          x0, x1, bands: curveBands(track), markers: lubricatorMarkers(trackId),
          panels: [muPanel(series), deltaPanel],
        });
      };
      card.redraw = redraw;
      const valuesAt = (x) => fields.map((f) => {
        const i = Math.min(f.baseline_mu.length - 1, Math.max(0, Math.floor((x - f.first_chainage_m) / f.segment_length_m)));
        return `${f.rail}: μ ${f.baseline_mu[i].toFixed(3)} → ${f.scenario_mu[i].toFixed(3)}`;
      });
      attachPlotInteraction(card, { ...track, id: `whatif-${trackId}`, lubTrack: trackId }, redraw, valuesAt);
    }
    children.push(el("div", { class: "whatif-grid" }, el("div", {}, ...tables), el("div", {}, ...plots)));
    out.replaceChildren(...children);
    for (const card of out.querySelectorAll(".plot")) card.redraw();
  }

  function buildWhatifForm() {
    for (const track of state.line.tracks.slice().sort(byNatural((t) => t.id))) {
      $("#wi-tracks").append(el("option", { value: track.id, text: track.id }));
      $("#curves-track").append(el("option", { value: track.id, text: track.id }));
    }
    // a first scenario to try: switch off the lubricator of the first sharp curve
    const first = state.lubricators.slice().sort((a, b) => a.track.localeCompare(b.track) || a.chainage_m - b.chainage_m)[0];
    if (first) addOverrideRow(first.id, "off");
    $("#wi-add").addEventListener("click", () => addOverrideRow(first?.id));
    $("#whatif-form").addEventListener("submit", runWhatif);
    $("#curves-track").addEventListener("change", renderCurves);
    $("#curves-sharp").addEventListener("change", renderCurves);
  }

  // ----- field readings: measured points over the predicted mu, residuals per curve ---------
  // GET /v1/lines/<line>/residuals (every kept residual, newest 1000) after each summary that
  // changed the aggregates, at most every READINGS_EVERY_MS; the plot shows one track, rail and
  // interface: the twin's field now (the rail's colour), each reading's measured mu with its
  // +-sigma bar (a span reading: a bar over its span) and the twin's prediction at the
  // reading's event time (an open square), which is what its residual compares.
  const READINGS_EVERY_MS = 2000;
  const MEASURED = "#cc79a7"; // Okabe-Ito reddish purple: apart from the rails and the minima
  const PREDICTED_AT = "#009e73";
  const readings = {
    residuals: [], curves: [], kept: 0, seq: null, aggregates: null,
    fetchedAt: 0, pending: false, wanted: false, dirty: false, plot: null, drawn: 0,
  };
  state.readings = readings;
  // the colours on the readings plot at chainage x (m) and mu, shifted right by dxPx css px
  window.lubtwin.readingPixel = (x, mu, dxPx = 0) => {
    const plot = readings.plot;
    if (!plot) return null;
    const dpr = window.devicePixelRatio || 1;
    const ctx = $("#rd-canvas").getContext("2d");
    const d = ctx.getImageData(Math.round((plot.xOf(x) + dxPx) * dpr), Math.round(plot.yOf(mu) * dpr) - 1, 1, 3).data;
    return [0, 4, 8].map((k) => `${d[k]},${d[k + 1]},${d[k + 2]}`);
  };

  function readingsSelection() {
    return { track: $("#rd-track").value, rail: $("#rd-rail").value, face: $("#rd-interface").value };
  }

  function buildReadings() {
    const select = $("#rd-track");
    for (const track of state.line.tracks.slice().sort(byNatural((t) => t.id))) {
      select.append(el("option", { value: track.id, text: track.id }));
    }
    for (const id of ["#rd-track", "#rd-rail", "#rd-interface"]) {
      $(id).addEventListener("change", () => { readings.dirty = true; });
    }
    refreshReadings();
  }

  // a summary carries the aggregates: fetch the residuals again when they changed
  function noteReadingsSummary(summary) {
    const aggregates = JSON.stringify(summary.residuals || null);
    if (aggregates === readings.aggregates) return;
    readings.aggregates = aggregates;
    readings.wanted = true;
  }

  async function refreshReadings() {
    if (readings.pending) return;
    readings.pending = true;
    readings.wanted = false;
    readings.fetchedAt = performance.now();
    try {
      const body = await getJSON(`v1/lines/${encodeURIComponent(state.line.id)}/residuals?limit=1000`);
      readings.residuals = body.residuals;
      readings.curves = body.curves;
      readings.kept = body.kept;
      readings.seq = body.seq;
      renderResiduals();
      readings.dirty = true;
    } catch (error) {
      $("#rd-status").textContent = `residuals not available: ${error.message}`;
    } finally {
      readings.pending = false;
    }
  }

  // called by the frame loop with the tracks whose fields were just drawn
  function readingsFrame(now, drawnTracks) {
    if (drawnTracks.includes($("#rd-track").value)) readings.dirty = true;
    if (readings.wanted && now - readings.fetchedAt >= READINGS_EVERY_MS) refreshReadings();
    if (readings.dirty) {
      readings.dirty = false;
      drawReadings();
    }
  }

  function readingPlace(r) {
    return r.chainage_m ?? (r.from_m + r.to_m) / 2;
  }

  function drawReadings() {
    const { track: trackId, rail, face } = readingsSelection();
    const track = trackInfo(trackId);
    const canvas = $("#rd-canvas");
    if (!track) return;
    const points = readings.residuals.filter((r) => r.track === trackId && r.rail === rail
      && r.interface === face && r.quantity === "mu");
    // the readings' stretch, padded (the whole track when there is none)
    let [x0, x1] = [0, track.length_m];
    if (points.length) {
      const lo = Math.min(...points.map((r) => r.chainage_m ?? r.from_m));
      const hi = Math.max(...points.map((r) => r.chainage_m ?? r.to_m));
      const pad = Math.max(50, 0.15 * (hi - lo));
      [x0, x1] = [Math.max(0, lo - pad), Math.min(track.length_m, hi + pad)];
    }
    const f = state.fields[`${trackId}/${rail}`];
    const now = f ? (face === "top_of_rail" ? f.adhesion_mu : f.mu) : null;
    let [lo, hi] = face === "top_of_rail" ? adhesionBounds() : muBounds();
    for (const r of points) {
      lo = Math.min(lo, r.measured - r.sigma, r.predicted);
      hi = Math.max(hi, r.measured + r.sigma, r.predicted);
    }
    const pad = 0.06 * (hi - lo);
    const ticks = [];
    for (let t = Math.ceil((lo - pad) / 0.1) * 0.1; t <= hi + pad; t += 0.1) ticks.push(+t.toFixed(2));
    const series = now ? [{ values: now, dx: f.dx, first: f.first, color: COLORS[rail], width: 1.6 }] : [];
    const plot = drawPlot(canvas, {
      x0, x1, bands: curveBands(track), markers: lubricatorMarkers(trackId),
      panels: [{
        label: `${face === "top_of_rail" ? "top-of-rail" : "gauge-face"} μ (-)`,
        yMin: lo - pad, yMax: hi + pad, ticks, format: (t) => t.toFixed(2), series,
      }],
    });
    if (!plot) return;
    const box = plot.layout[0];
    const yOf = (v) => box.top + box.height - ((v - box.panel.yMin) / (box.panel.yMax - box.panel.yMin)) * box.height;
    const ctx = canvas.getContext("2d");
    for (const r of points) {
      const x = plot.xOf(readingPlace(r));
      ctx.strokeStyle = PREDICTED_AT;
      ctx.lineWidth = 1.5;
      ctx.strokeRect(x - 3.5, yOf(r.predicted) - 3.5, 7, 7);
      ctx.strokeStyle = MEASURED;
      ctx.fillStyle = MEASURED;
      ctx.lineWidth = 1.5;
      ctx.beginPath(); // the +-sigma bar, and the span of a span reading
      ctx.moveTo(x, yOf(r.measured + r.sigma));
      ctx.lineTo(x, yOf(r.measured - r.sigma));
      for (const v of [r.measured + r.sigma, r.measured - r.sigma]) {
        ctx.moveTo(x - 4, yOf(v));
        ctx.lineTo(x + 4, yOf(v));
      }
      if (r.chainage_m === null || r.chainage_m === undefined) {
        ctx.moveTo(plot.xOf(r.from_m), yOf(r.measured));
        ctx.lineTo(plot.xOf(r.to_m), yOf(r.measured));
      }
      ctx.stroke();
      ctx.beginPath();
      ctx.arc(x, yOf(r.measured), 4, 0, 2 * Math.PI);
      ctx.fill();
    }
    readings.plot = { xOf: plot.xOf, yOf };
    readings.drawn += 1;
    canvas.dataset.points = String(points.length);
    canvas.dataset.range = `${Math.round(x0)}-${Math.round(x1)}`;
    $("#rd-status").textContent = `${points.length} of ${readings.kept} readings here · residual = measured − predicted (at the reading's time)`;
  }

  function renderResiduals() {
    const rows = readings.curves.slice()
      .sort((a, b) => NATURAL.compare(a.track, b.track) || NATURAL.compare(a.curve, b.curve)
        || a.interface.localeCompare(b.interface) || a.quantity.localeCompare(b.quantity))
      .map((c) => el("tr", { "data-residual-curve": `${c.track}/${c.curve}/${c.interface}/${c.quantity}` },
        el("td", { text: c.track }),
        el("td", { class: "text", text: c.curve }),
        el("td", { class: "text", text: c.interface.replace(/_/g, " ") }),
        el("td", { class: "text", text: c.quantity }),
        el("td", { text: String(c.count) }),
        el("td", { class: Math.abs(c.bias) > c.rms / 2 ? "worse" : "", text: (c.bias >= 0 ? "+" : "") + c.bias.toFixed(3) }),
        el("td", { text: c.rms.toFixed(3) }),
        el("td", { class: "text", text: `${formatEventTime(c.last_time_ns)}: ${c.last_measured.toFixed(3)} → ${c.last_predicted.toFixed(3)}` })));
    if (!rows.length) rows.push(el("tr", {}, el("td", { colspan: 8, class: "text hint", text: "no field reading yet (lubtwin measurements import)" })));
    $("#residuals tbody").replaceChildren(...rows);
  }

  // ----- optimise dosing: a job, its progress, the proposal beside today, apply ---------------
  const OPT_POLL_MS = 700;
  const optUrl = (suffix = "") => `v1/lines/${encodeURIComponent(state.line.id)}/optimise${suffix}`;

  function settingText(s) {
    if (!s) return "–";
    if (!s.enabled) return "off";
    const c = s.controller;
    if (c.type === "per_wheel") return `${fmt(c.dose_g, 1)} g per wheel every ${c.every_n_trains} train${c.every_n_trains > 1 ? "s" : ""}`;
    return controllerText(c);
  }

  function lifeText(days) {
    return days === null || days === undefined ? "never empties" : `${fmt(days, 1)} d`;
  }

  async function startOptimisation(ev) {
    ev.preventDefault();
    const hours = Number($("#opt-hours").value);
    $("#optimise-result").replaceChildren();
    $("#optimise-applied").replaceChildren();
    $("#opt-apply-form").hidden = true;
    try {
      const job = await getJSON(optUrl(), {
        method: "POST", headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ horizon: { type: "hours", hours } }),
      });
      state.optimise = { job, applied: null };
      showOptimisation(job);
      pollOptimisation(job.id);
    } catch (error) {
      showOptimiseError(error);
    }
  }

  function showOptimiseError(error) {
    const fields = (error.body?.error?.fields || []).map((f) => `\n• ${f.loc.join(".")}: ${f.message}`).join("");
    const retry = error.status === 429 ? " (another optimisation runs on this line)" : "";
    $("#opt-status").textContent = "";
    $("#optimise-result").replaceChildren(el("div", { class: "error", text: `${error.message}${retry}${fields}` }));
  }

  async function pollOptimisation(jobId) {
    for (;;) {
      await sleep(OPT_POLL_MS);
      if (state.optimise?.job.id !== jobId) return; // a newer job replaced it
      let job;
      try {
        job = await getJSON(optUrl(`/${jobId}`));
      } catch (error) {
        if (error.status === 404) { showOptimiseError(error); return; }
        continue; // the server is busy or restarting: keep asking
      }
      state.optimise.job = job;
      showOptimisation(job);
      if (!["queued", "running"].includes(job.status)) return;
    }
  }

  function showOptimisation(job) {
    const running = job.status === "queued" || job.status === "running";
    $("#opt-start").disabled = running;
    $("#opt-cancel").hidden = !running;
    const bar = $("#opt-progress");
    bar.hidden = !running;
    bar.value = job.progress;
    const where = job.status === "queued" && job.queue_position ? ` (${job.queue_position} ahead)` : "";
    const how = job.status === "done" && job.result
      ? `${job.result.runs} what-if runs in ${fmt(job.result.elapsed_s, 1)} s; the proposal is below` : job.message;
    $("#opt-status").textContent = `${job.status}${where}: ${how}` +
      (running ? ` · ${fmt(job.progress * 100, 0)} %` : "");
    $("#opt-status").dataset.status = job.status;
    if (job.status === "done" && job.result && !$("#opt-lubricators")) renderProposal(job.result);
    if (job.status === "failed") {
      $("#optimise-result").replaceChildren(el("div", { class: "error", text: `the optimisation failed: ${job.error}` }));
    }
  }

  async function cancelOptimisation() {
    const job = state.optimise?.job;
    if (!job) return;
    try {
      showOptimisation(await getJSON(optUrl(`/${job.id}`), { method: "DELETE" }));
    } catch (error) {
      showOptimiseError(error);
    }
  }

  function renderProposal(result) {
    const out = $("#optimise-result");
    const h = result.horizon;
    const children = [el("p", { class: "meta", text:
      `On state #${result.seq}: ${h.passages} passages over ${fmt(h.days * 24, 1)} h (${h.source}) from ` +
      `${formatEventTime(h.start_time_ns)}; ${result.runs} what-if runs in ${fmt(result.elapsed_s, 1)} s. ` +
      `Per-day figures divide by ${fmt(h.days, 2)} days.` })];

    // totals: today, proposed, difference
    const metrics = [
      ["grease (g/day)", (x) => x.grease_g_per_day, 1, false],
      ["top-of-rail product (g/day)", (x) => x.tor_product_g_per_day, 1, false],
      ["targets met", (x) => x.targets_met, 0, true],
      ["coverage (%)", (x) => x.coverage * 100, 1, true],
      ["adhesion margin (μ)", (x) => x.adhesion_margin_mu, 3, true],
      ["shortest reservoir life (d)", (x) => x.min_reservoir_life_days ?? Infinity, 1, true],
    ];
    const cell = (v, d) => el("td", { text: Number.isFinite(v) ? fmt(v, d) : "never empties" });
    children.push(el("h3", { text: "Totals" }), el("div", { class: "table-wrap" }, el("table", { class: "data", id: "opt-totals" },
      el("thead", {}, el("tr", {}, el("th", { text: "" }), ...metrics.map(([name]) => el("th", { text: name })))),
      el("tbody", {},
        el("tr", { class: "baseline" }, el("td", { text: "today" }), ...metrics.map(([, f, d]) => cell(f(result.today), d))),
        el("tr", { class: "scenario" }, el("td", { text: "proposed" }), ...metrics.map(([, f, d]) => cell(f(result.proposed), d))),
        el("tr", { class: "delta" }, el("td", { text: "difference" }), ...metrics.map(([, f, d, up]) => {
          const [a, b] = [f(result.today), f(result.proposed)];
          return Number.isFinite(a) && Number.isFinite(b) ? deltaCell(a, b, d, up) : el("td", { text: "–" });
        }))))));

    const tables = [renderProposalLubricators(result), renderProposalCurves(result), renderInfeasible(result)];
    const front = el("div", { class: "plot" }, el("canvas", { class: "front", id: "opt-front" }));
    children.push(el("div", { class: "optimise-grid" }, ...tables,
      el("div", { class: "front-box" }, el("h3", { text: "Grease per day against coverage" }),
        el("span", { class: "legend" },
          el("span", {}, el("i", { style: "background:#a3abb5;height:6px;width:6px;border-radius:3px" }), "evaluated"),
          el("span", {}, el("i", { class: "left" }), "front"),
          el("span", {}, el("i", { style: "background:#b3261e;height:8px;width:8px" }), "today"),
          el("span", {}, el("i", { style: "background:#1b7f3b;height:8px;width:8px" }), "proposed")),
        front)));
    out.replaceChildren(...children);
    front.redraw = () => drawFront($("canvas", front), result);
    front.redraw();
    $("#opt-apply-form").hidden = false;
  }

  function renderProposalLubricators(result) {
    const rows = result.lubricators.slice().sort(byNatural((l) => l.id)).map((l) => el("tr", {
      "data-lubricator": l.id, class: l.change ? "highlight" : "" },
    el("td", { class: "text", text: l.id }),
    el("td", { class: "text", text: l.kind }),
    el("td", { class: "text", text: settingText(l.today) }),
    el("td", { class: "text", text: l.fixed ? "fixed" : l.change ? settingText(l.proposed) : "unchanged" }),
    el("td", { text: fmt(l.today_grease_g_per_day, 1) }),
    deltaCell(l.today_grease_g_per_day, l.proposed_grease_g_per_day, 1, false),
    el("td", { text: lifeText(l.today_reservoir_life_days) }),
    el("td", { text: lifeText(l.proposed_reservoir_life_days) }),
    el("td", { text: fmt(l.refill_interval_days, 0) })));
    return el("div", {}, el("h3", { text: "Lubricators: today and proposed" }),
      el("div", { class: "table-wrap" }, el("table", { class: "data", id: "opt-lubricators" },
        el("thead", {}, el("tr", {}, ...["lubricator", "kind", "today", "proposed", "g/day today", "Δ g/day",
          "reservoir today", "proposed", "refill (d)"].map((t, i) => el("th", { class: i < 4 ? "text" : "", text: t })))),
        el("tbody", {}, ...rows))));
  }

  function renderProposalCurves(result) {
    const met = (ok) => el("td", { class: ok ? "met" : "unmet", text: ok ? "met" : "not met" });
    const rows = result.curves.slice().sort(byNatural((c) => c.target)).map((c) => el("tr", { "data-target": c.target },
      el("td", { class: "text", text: c.target }),
      el("td", { class: "text", text: c.kind === "gauge_face" ? "gauge face" : "top of rail" }),
      el("td", { text: c.radius_m ? fmt(c.radius_m, 0) : "–" }),
      el("td", { class: "text", text: c.mu_min !== null && c.mu_min !== undefined ? `${fmt(c.mu_min, 2)}–${fmt(c.mu_max, 2)}` : `≤ ${fmt(c.mu_max, 2)}` }),
      el("td", { text: `${fmt(c.min_fraction * 100, 0)} %` }),
      el("td", { text: `${fmt(c.today_fraction * 100, 1)} %` }), met(c.today_met),
      el("td", { text: `${fmt(c.proposed_fraction * 100, 1)} %` }), met(c.proposed_met),
      el("td", { class: "text", text: c.feasible ? (c.owners?.length ? c.owners.join(", ") : c.owner || "–") : "infeasible" })));
    return el("div", {}, el("h3", { text: "Coverage per target: today and proposed" }),
      el("div", { class: "table-wrap" }, el("table", { class: "data", id: "opt-curves" },
        el("thead", {}, el("tr", {}, ...["target", "where", "R (m)", "μ band", "needed", "today", "", "proposed", "", "lubricator"]
          .map((t, i) => el("th", { class: i < 2 || i === 9 ? "text" : "", text: t })))),
        el("tbody", {}, ...rows))));
  }

  function renderInfeasible(result) {
    if (!result.infeasible.length) return el("p", { class: "meta", text: "Every target can be met with the allowed settings." });
    return el("div", {}, el("h3", { text: "Targets that cannot be met" }),
      el("ul", { id: "opt-infeasible" }, ...result.infeasible.map((t) =>
        el("li", { "data-target": t.target }, el("b", { text: `${t.target} (${t.code.replace(/_/g, " ")}): ` }), t.reason))));
  }

  // grease per day (x) against coverage (y): every evaluated set, the front, today, proposal
  function drawFront(canvas, result) {
    const dpr = window.devicePixelRatio || 1;
    const width = canvas.clientWidth;
    const height = canvas.clientHeight;
    if (!width || !height) return;
    canvas.width = Math.round(width * dpr);
    canvas.height = Math.round(height * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, width, height);
    const box = { left: 58, right: 34, top: 12, bottom: 34 };
    const points = [...result.evaluated, ...result.front];
    // as the optimiser's front.png: the axis ends at 1.5 x today's or the proposal's grease
    // (every unit at its most would squash the rest), sets beyond it drawn on the edge
    const total = (t) => t.grease_g_per_day + t.tor_product_g_per_day;
    const xMax = niceMax(Math.max(1, 1.5 * Math.max(total(result.today), total(result.proposed))));
    const xOf = (g) => box.left + (Math.min(g, xMax) / xMax) * (width - box.left - box.right);
    const yOf = (c) => height - box.bottom - c * (height - box.top - box.bottom);
    ctx.strokeStyle = "#d9dde3";
    ctx.fillStyle = "#5f6b7a";
    ctx.font = "11px system-ui, sans-serif";
    ctx.lineWidth = 1;
    for (const c of [0, 0.25, 0.5, 0.75, 1]) {
      ctx.beginPath(); ctx.moveTo(box.left, yOf(c)); ctx.lineTo(width - box.right, yOf(c)); ctx.stroke();
      ctx.textAlign = "right"; ctx.fillText(`${c * 100} %`, box.left - 6, yOf(c) + 4);
    }
    const step = niceStep(xMax, 6);
    for (let g = 0; g <= xMax + 1e-9; g += step) {
      ctx.textAlign = "center"; ctx.fillText(fmt(g, Number.isInteger(step) ? 0 : 1), xOf(g), height - box.bottom + 14);
    }
    ctx.fillText("grease + top-of-rail product (g/day)", (box.left + width - box.right) / 2, height - 4);
    ctx.save(); ctx.translate(12, (box.top + height - box.bottom) / 2); ctx.rotate(-Math.PI / 2);
    ctx.fillText("coverage", 0, 0); ctx.restore();
    ctx.fillStyle = "#a3abb5";
    for (const p of result.evaluated) {
      ctx.beginPath(); ctx.arc(xOf(p.grease_g_per_day), yOf(p.coverage), 2.5, 0, 2 * Math.PI); ctx.fill();
    }
    const front = result.front.slice().sort((a, b) => a.grease_g_per_day - b.grease_g_per_day);
    ctx.strokeStyle = COLORS.left; ctx.lineWidth = 1.6;
    ctx.beginPath();
    front.forEach((p, i) => (i ? ctx.lineTo : ctx.moveTo).call(ctx, xOf(p.grease_g_per_day), yOf(p.coverage)));
    ctx.stroke();
    const mark = (g, c, colour) => { ctx.fillStyle = colour; ctx.fillRect(xOf(g) - 4, yOf(c) - 4, 8, 8); };
    mark(total(result.today), result.today.coverage, "#b3261e");
    mark(total(result.proposed), result.proposed.coverage, "#1b7f3b");
    canvas.dataset.points = String(points.length);
  }

  async function applyProposal(ev) {
    ev.preventDefault();
    const job = state.optimise?.job;
    if (!job || job.status !== "done") return;
    const button = $("#opt-apply");
    button.disabled = true;
    try {
      const applied = await getJSON(optUrl(`/${job.id}/apply`), {
        method: "POST", headers: { "X-API-Key": $("#opt-key").value },
      });
      state.optimise.applied = applied;
      renderApplied(applied);
      refreshLubricators();
    } catch (error) {
      $("#optimise-applied").replaceChildren(el("div", { class: "error", text: error.message }));
    } finally {
      button.disabled = false;
    }
  }

  function renderApplied(applied) {
    const rows = applied.lubricators.slice().sort(byNatural((r) => r.lubricator)).map((r) => el("tr", { "data-lubricator": r.lubricator, class: r.outcome },
      el("td", { class: "text", text: r.lubricator }),
      el("td", { class: "text", text: r.outcome }),
      el("td", { class: "text", text: settingText(r) }),
      el("td", { class: "text", text: r.command_id || "–" })));
    $("#optimise-applied").replaceChildren(
      el("h3", { text: `Applied: ${applied.sent} command${applied.sent === 1 ? "" : "s"} sent as desired settings` }),
      el("table", { class: "data", id: "opt-applied" },
        el("thead", {}, el("tr", {}, ...["lubricator", "outcome", "settings", "command"].map((t) => el("th", { class: "text", text: t })))),
        el("tbody", {}, ...rows)));
  }

  function buildOptimisePanel() {
    $("#optimise-form").addEventListener("submit", startOptimisation);
    $("#opt-cancel").addEventListener("click", cancelOptimisation);
    $("#opt-apply-form").addEventListener("submit", applyProposal);
  }

  // ----- the frame loop --------------------------------------------------------------------
  let lastDraw = 0;
  let lastTable = 0;
  function frame(now) {
    if (now - lastDraw >= DRAW_EVERY_MS && state.dirtyTracks.size) {
      lastDraw = now;
      const tracks = [...state.dirtyTracks];
      state.dirtyTracks.clear();
      for (const t of tracks) drawTrack(t);
      readingsFrame(now, tracks);
    } else {
      readingsFrame(now, []);
    }
    if (state.headerDirty) {
      state.headerDirty = false;
      renderHeader();
    }
    if (state.tableDirty && now - lastTable >= TABLE_EVERY_MS) {
      lastTable = now;
      state.tableDirty = false;
      renderCurves();
      renderLubricators();
      renderBalance();
      renderZoneBalance();
    }
    requestAnimationFrame(frame);
  }

  async function refreshLubricators() {
    try {
      state.lubricators = await getJSON(`v1/lines/${encodeURIComponent(state.line.id)}/lubricators`);
      state.tableDirty = true;
      for (const t of state.line.tracks) state.dirtyTracks.add(t.id);
    } catch (_) { /* shown by the stream's status */ }
  }

  async function boot() {
    const wanted = new URLSearchParams(window.location.search).get("line");
    for (;;) {
      try {
        const lines = await getJSON("v1/lines");
        if (!lines.length) throw new Error("the API serves no line");
        state.line = lines.find((l) => l.id === wanted) || lines[0];
        state.lubricators = await getJSON(`v1/lines/${encodeURIComponent(state.line.id)}/lubricators`);
        if (lines.length > 1) {
          const select = $("#line-select");
          for (const l of lines.slice().sort(byNatural((x) => x.id))) select.append(el("option", { value: l.id, selected: l.id === state.line.id, text: l.id }));
          select.hidden = false;
          select.addEventListener("change", () => { window.location.search = `?line=${encodeURIComponent(select.value)}`; });
        }
        break;
      } catch (error) {
        setConnection("waiting", `waiting for the twin: ${error.message}`);
        await sleep(1000);
      }
    }
    $("#line-name").textContent = `${state.line.name} (${state.line.id})`;
    document.title = `lubtwin · ${state.line.id} · live friction`;
    state.seq = state.line.seq;
    state.eventTimeNs = state.line.event_time_ns;
    renderHeader();
    for (const track of state.line.tracks) buildTrack(track);
    buildWhatifForm();
    buildReadings();
    buildOptimisePanel();
    renderCurves();
    renderLubricators();
    renderBalance();
    renderZoneBalance();
    connect();
    window.addEventListener("resize", () => {
      for (const t of state.line.tracks) state.dirtyTracks.add(t.id);
      for (const card of document.querySelectorAll("#whatif-result .plot, #optimise-result .plot")) card.redraw?.();
      readings.dirty = true;
    });
    setInterval(tickAge, 1000);
    setInterval(refreshLubricators, 15000);
    requestAnimationFrame(frame);
  }

  boot();
})();
