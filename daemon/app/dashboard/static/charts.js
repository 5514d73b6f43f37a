"use strict";
// The dashboard's charts, drawn on canvases with nothing but the 2D context: a history of
// samples over the last seconds, the joints' strip charts, a time series with thresholds and
// the learning curves. Colours come from the page's CSS variables, so they mean the same
// thing everywhere.

const Charts = (() => {
  const css = (name) => getComputedStyle(document.documentElement).getPropertyValue(name).trim();

  // Size the canvas to its box at the screen's pixel density; returns the context in CSS px.
  function fit(canvas) {
    const dpr = window.devicePixelRatio || 1;
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== Math.round(w * dpr) || canvas.height !== Math.round(h * dpr)) {
      canvas.width = Math.round(w * dpr);
      canvas.height = Math.round(h * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    return { ctx, w, h };
  }

  // Samples (t, {name: value}) over the last `span` seconds of t.
  class History {
    constructor(span) { this.span = span; this.t = []; this.v = []; }
    push(t, values) {
      if (this.t.length && t < this.t[this.t.length - 1]) { this.t = []; this.v = []; }
      this.t.push(t); this.v.push(values);
      const oldest = t - this.span;
      let drop = 0;
      while (drop < this.t.length && this.t[drop] < oldest) drop++;
      if (drop) { this.t.splice(0, drop); this.v.splice(0, drop); }
    }
    get now() { return this.t.length ? this.t[this.t.length - 1] : 0; }
    series(name) { return this.v.map((v) => v[name]); }
  }

  // A polyline through (xs[i], ys[i]), broken where a value is null.
  function polyline(ctx, xs, ys, style) {
    ctx.save();
    ctx.strokeStyle = style.color; ctx.lineWidth = style.width || 2;
    ctx.setLineDash(style.dash || []);
    ctx.lineJoin = "round";
    ctx.beginPath();
    let pen = false;
    for (let i = 0; i < xs.length; i++) {
      if (ys[i] === null || ys[i] === undefined || !isFinite(ys[i])) { pen = false; continue; }
      if (pen) ctx.lineTo(xs[i], ys[i]); else ctx.moveTo(xs[i], ys[i]);
      pen = true;
    }
    ctx.stroke();
    ctx.restore();
  }

  function hline(ctx, x0, x1, y, color, dash, width) {
    ctx.save(); ctx.strokeStyle = color; ctx.lineWidth = width || 1; ctx.setLineDash(dash || []);
    ctx.beginPath(); ctx.moveTo(x0, y); ctx.lineTo(x1, y); ctx.stroke(); ctx.restore();
  }

  function label(ctx, text, x, y, align, color, size) {
    ctx.save(); ctx.fillStyle = color || css("--muted");
    ctx.font = `${size || 11}px system-ui, sans-serif`;
    ctx.textAlign = align || "left"; ctx.textBaseline = "middle";
    ctx.fillText(text, x, y); ctx.restore();
  }

  // One joint over the last `span` s: position, target and limits above, command below.
  function stripJoint(canvas, hist, j) {
    const { ctx, w, h } = fit(canvas);
    const L = 46, R = 8, top = 4, split = Math.round(h * 0.6), bottom = h - 16;
    const t1 = hist.now, t0 = t1 - hist.span;
    const xs = hist.t.map((t) => L + ((t - t0) / hist.span) * (w - L - R));
    const pos = hist.series("pos"), tgt = hist.series("target"), cmd = hist.series("cmd");
    // The position axis spans the limits, widened to show anything outside them.
    let lo = j.lo, hi = j.hi;
    for (const v of pos.concat(tgt)) if (v !== null && isFinite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    const pad = 0.06 * (hi - lo || 1);
    lo -= pad; hi += pad;
    const y = (v) => (v === null ? null : top + (1 - (v - lo) / (hi - lo)) * (split - top));
    ctx.fillStyle = "#fafbfc"; ctx.fillRect(L, top, w - L - R, split - top);
    ctx.fillStyle = "rgba(198, 40, 40, 0.08)";  // beyond the limits
    ctx.fillRect(L, top, w - L - R, y(j.hi) - top);
    ctx.fillRect(L, y(j.lo), w - L - R, split - y(j.lo));
    hline(ctx, L, w - R, y(j.hi), css("--limit"), [2, 3], 1.5);
    hline(ctx, L, w - R, y(j.lo), css("--limit"), [2, 3], 1.5);
    label(ctx, j.hi.toFixed(2), L - 5, y(j.hi), "right", css("--limit"));
    label(ctx, j.lo.toFixed(2), L - 5, y(j.lo), "right", css("--limit"));
    polyline(ctx, xs, tgt.map(y), { color: css("--target"), width: 2.5, dash: [7, 5] });
    polyline(ctx, xs, pos.map(y), { color: css("--pos"), width: 2.5 });
    // Command band: zero in the middle, +-vmax at its edges.
    const c0 = split + 8, c1 = bottom, cm = (c0 + c1) / 2;
    const yc = (v) => (v === null ? null : cm - (Math.max(-j.vmax, Math.min(j.vmax, v)) / j.vmax) * (c1 - c0) / 2);
    ctx.fillStyle = "#f4f8f5"; ctx.fillRect(L, c0, w - L - R, c1 - c0);
    hline(ctx, L, w - R, cm, "#9aa6b2", [], 1);
    label(ctx, `+${j.vmax.toFixed(1)}`, L - 5, c0 + 5, "right", css("--command"));
    label(ctx, "0", L - 5, cm, "right", css("--command"));
    label(ctx, `−${j.vmax.toFixed(1)}`, L - 5, c1 - 4, "right", css("--command"));
    polyline(ctx, xs, cmd.map(yc), { color: css("--command"), width: 2 });
    for (let s = 0; s <= hist.span; s += 2) {
      const x = L + (s / hist.span) * (w - L - R);
      label(ctx, s === hist.span ? "now" : `−${hist.span - s} s`, x, h - 5, s === 0 ? "left" : s === hist.span ? "right" : "center");
    }
  }

  // Values over the last `span` s, on 0..max with dashed threshold lines.
  function timeSeries(canvas, hist, name, thresholds, unit) {
    const { ctx, w, h } = fit(canvas);
    const L = 30, R = 6, top = 6, bottom = h - 14;
    const v = hist.series(name);
    const max = Math.max(2, ...v.filter((x) => x !== null).map((x) => x * 1.15));
    const t0 = hist.now - hist.span;
    const xs = hist.t.map((t) => L + ((t - t0) / hist.span) * (w - L - R));
    const y = (x) => (x === null ? null : bottom - (Math.min(x, max) / max) * (bottom - top));
    ctx.fillStyle = "#fafbfc"; ctx.fillRect(L, top, w - L - R, bottom - top);
    let lastY = Infinity;
    for (const th of thresholds) {  // lowest first; a label too close to the last is left out
      if (th.value > max) continue;
      hline(ctx, L, w - R, y(th.value), th.color, [4, 3], 1.2);
      if (lastY - y(th.value) > 12) label(ctx, th.label, L + 4, y(th.value) - 7, "left", th.color);
      lastY = y(th.value);
    }
    label(ctx, `${max.toFixed(1)}`, L - 4, top + 4, "right");
    label(ctx, "0", L - 4, bottom, "right");
    label(ctx, unit, 2, (top + bottom) / 2, "left");
    polyline(ctx, xs, v.map(y), { color: css("--pos"), width: 1.8 });
    label(ctx, `−${hist.span} s`, L, h - 5, "left"); label(ctx, "now", w - R, h - 5, "right");
  }

  // Curves [{color, dashed, points: [[x, y], ...]}] on axes from 0; `empty` when none.
  function curves(canvas, series, opts) {
    const { ctx, w, h } = fit(canvas);
    const L = 44, R = 10, top = 8, bottom = h - 26;
    ctx.fillStyle = "#fafbfc"; ctx.fillRect(L, top, w - L - R, bottom - top);
    const pts = series.flatMap((s) => s.points);
    if (!pts.length) {
      label(ctx, opts.empty, (L + w - R) / 2, (top + bottom) / 2, "center", css("--muted"), 14);
      return;
    }
    const xmax = Math.max(1, ...pts.map((p) => p[0]));
    const ymax = Math.max(0.05, ...pts.map((p) => p[1])) * 1.1;
    const X = (x) => L + (x / xmax) * (w - L - R), Y = (v) => bottom - (v / ymax) * (bottom - top);
    for (let k = 0; k <= 4; k++) {
      const v = (ymax * k) / 4;
      hline(ctx, L, w - R, Y(v), "#e3e8ee", [], 1);
      label(ctx, v.toFixed(2), L - 4, Y(v), "right");
    }
    for (let k = 0; k <= 4; k++) label(ctx, ((xmax * k) / 4).toFixed(k ? 1 : 0), X((xmax * k) / 4), bottom + 9, "center");
    label(ctx, opts.xlabel, (L + w - R) / 2, h - 5, "center");
    label(ctx, "rad", 2, top + 4, "left");
    for (const s of series) {
      polyline(ctx, s.points.map((p) => X(p[0])), s.points.map((p) => Y(p[1])),
        { color: s.color, width: 2.2, dash: s.dashed ? [6, 4] : [] });
      ctx.fillStyle = s.color;
      for (const p of s.points) { ctx.beginPath(); ctx.arc(X(p[0]), Y(p[1]), 2.5, 0, 2 * Math.PI); ctx.fill(); }
    }
  }

  return { History, stripJoint, timeSeries, curves };
})();
