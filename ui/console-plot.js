// Stacked time-series panels sharing one time axis, drawn by uPlot (ui/vendor/uplot, loaded by
// index.html as the global `uPlot`): one chart per panel, their cursors synced, with vertical
// onset markers drawn by a draw hook and dragged with mouse, pen or touch.
//
//   const plot = new TracePlot(element, { panels, onDraft, onHover });
//   plot.setData(t_s, { f_h_n: [...], ... });      // absolute times; shown from the first
//   plot.setMarkers([{ subtask: "driving", source: "truth", t: 75.18, draggable: true }]);
//   plot.setDraft("contact", 79.6);                  // a not yet saved manual onset
//
// onDraft(subtask, t, final) is called while a marker is dragged (final on release); the
// marker snaps to the nearest sample and stays inside the trial and on its side of the other
// subtask's onset. Wheel zooms the time axis around the pointer, dragging empty space pans,
// double-click shows everything again; a legend entry hides or shows its series.

const uPlot = globalThis.uPlot;

const TAB_PX = 24; // above the first panel: the tabs of the onsets that count
const AXIS_PX = 42; // below the last panel: time ticks and "s since arm"
const GAP_PX = 12;
const Y_AXIS_PX = 62; // fixed, so every panel's plot area starts at the same x
const RIGHT_PX = 14;
const HIT_PX = 8;
const FONT = "12px system-ui, sans-serif";

/** Trace colours used wherever the console draws these signals (docs/console.md, Plots). */
export const SIGNAL_COLORS = { f_h_n: "#1f6feb", f_int_n: "#2da44e" };
export const MARKER_COLORS = { driving: "#7b3fd1", contact: "#d0461b" };
const SOURCE_DASH = { truth: [], auto: [3, 3], manual: [], draft: [7, 4] };
const SOURCE_WIDTH = { truth: 1.5, auto: 1.5, manual: 2.5, draft: 2.5 };

/** A tick value with as many decimals as the step between ticks needs (0.25 -> 2), at most 4. */
function tickText(v, step) {
  let digits = 0;
  const off = (d) => Math.abs(step * 10 ** d - Math.round(step * 10 ** d));
  while (digits < 4 && off(digits) > 1e-6) digits += 1;
  return v.toFixed(digits);
}

/** Index of the sample nearest to t in the increasing array `t`. */
export function nearestIndex(t, value) {
  let lo = 0;
  let hi = t.length - 1;
  if (hi < 0) return -1;
  while (hi - lo > 1) {
    const mid = (lo + hi) >> 1;
    if (t[mid] < value) lo = mid;
    else hi = mid;
  }
  return Math.abs(t[lo] - value) <= Math.abs(t[hi] - value) ? lo : hi;
}

/** The y range of a panel from the shown data: at least minSpan wide, 6 % padding. */
function autoRange(panel) {
  return (u, lo, hi) => {
    if (lo === null || hi === null || !Number.isFinite(lo) || !Number.isFinite(hi)) {
      lo = 0;
      hi = 1;
    }
    if (hi - lo < (panel.minSpan || 1e-9)) {
      const mid = (hi + lo) / 2;
      const half = (panel.minSpan || Math.max(Math.abs(mid) * 0.1, 1e-6)) / 2;
      lo = mid - half;
      hi = mid + half;
    }
    const pad = (hi - lo) * 0.06;
    return [lo - pad, hi + pad];
  };
}

let plotCount = 0;

export class TracePlot {
  constructor(element, { panels, onDraft = () => {}, onHover = () => {} }) {
    if (!uPlot) throw new Error("uPlot is not loaded (ui/vendor/uplot/uPlot.iife.min.js)");
    this.el = element;
    this.el.classList.add("trace-plot");
    this.panels = panels;
    this.onDraft = onDraft;
    this.onHover = onHover;
    this.t = [];
    this.t0 = 0;
    this.cols = {};
    this.markers = [];
    this.drafts = {};
    this.view = null; // [t0, t1] shown, absolute s
    this.drag = null;
    this.sync = uPlot.sync(`trace-plot-${(plotCount += 1)}`);
    this.emptyNote = document.createElement("div");
    this.emptyNote.className = "trace-plot-empty";
    this.emptyNote.textContent = "No samples";
    const { width, heights } = this.layout();
    this.charts = panels.map((panel, i) => this.makeChart(panel, i, width, heights[i]));
    this.el.append(this.emptyNote);
    this.resize = new ResizeObserver(() => this.fit());
    this.resize.observe(element);
    element.addEventListener("pointerdown", (e) => this.pointerDown(e));
    element.addEventListener("pointermove", (e) => this.pointerMove(e));
    element.addEventListener("pointerup", (e) => this.pointerUp(e));
    element.addEventListener("pointercancel", (e) => this.pointerUp(e));
    element.addEventListener("wheel", (e) => this.wheel(e), { passive: false });
    element.addEventListener("dblclick", (e) => {
      if (!e.target.closest(".u-legend")) this.setView(null);
    });
    this.setData([], {});
  }

  destroy() {
    this.resize.disconnect();
    for (const u of this.charts) u.destroy();
    this.charts = [];
  }

  setData(t, cols) {
    this.t = t;
    this.t0 = t.length ? t[0] : 0;
    this.cols = cols;
    this.view = null;
    const x = t.map((v) => v - this.t0);
    const clean = (col, offset) => (col ? x.map((_, i) => (col[i] === null || !Number.isFinite(col[i]) ? null : col[i] + offset)) : x.map(() => null));
    this.panels.forEach((panel, i) => {
      this.charts[i].setData([x, ...panel.series.map((s) => clean(cols[s.key], s.offset || 0))], true);
    });
    this.emptyNote.hidden = t.length > 0;
    this.el.dataset.empty = t.length ? "" : "1";
    this.redraw();
  }

  setMarkers(markers) {
    this.markers = markers;
    this.redraw();
  }

  setDraft(subtask, t) {
    if (t === null || t === undefined) delete this.drafts[subtask];
    else this.drafts[subtask] = t;
    this.redraw();
  }

  get range() {
    const n = this.t.length;
    return n ? [this.t[0], this.t[n - 1]] : [0, 1];
  }

  get shown() {
    return this.view || this.range;
  }

  /** The marker that is dragged for each subtask: the draft, else the draggable one. */
  handles() {
    const out = {};
    for (const m of this.markers) if (m.draggable) out[m.subtask] = m.t;
    for (const [subtask, t] of Object.entries(this.drafts)) out[subtask] = t;
    return out;
  }

  // ------------------------------------------------------------------ charts

  /** Width and the chart heights: plot areas shared by weight, the first and last carry the extras. */
  layout() {
    const rect = this.el.getBoundingClientRect();
    const width = Math.max(200, Math.floor(rect.width));
    const height = Math.max(120 + 20 * this.panels.length, Math.floor(rect.height));
    const n = this.panels.length;
    const inner = height - TAB_PX - AXIS_PX - GAP_PX * (n - 1);
    const total = this.panels.reduce((sum, p) => sum + (p.weight || 1), 0);
    let used = 0;
    const heights = this.panels.map((panel, i) => {
      const extra = (i === 0 ? TAB_PX : GAP_PX / 2) + (i === n - 1 ? AXIS_PX : GAP_PX / 2);
      const h = i === n - 1 ? height - used : Math.round((inner * (panel.weight || 1)) / total + extra);
      used += h;
      return h;
    });
    return { width, heights };
  }

  fit() {
    const { width, heights } = this.layout();
    this.charts.forEach((u, i) => {
      if (u.width !== width || u.height !== heights[i]) u.setSize({ width, height: heights[i] });
    });
  }

  makeChart(panel, i, width, height) {
    const first = i === 0;
    const last = i === this.panels.length - 1;
    const box = document.createElement("div");
    box.className = "trace-panel";
    this.el.append(box);
    const grid = { stroke: "#e3e7ec", width: 1 };
    const xAxis = last
      ? { scale: "x", font: FONT, stroke: "#5b6472", grid, ticks: { stroke: "#c5ccd5", size: 4 }, size: 26, space: 90,
          label: "s since arm", labelSize: 16, labelGap: 0, labelFont: FONT,
          values: (u, splits, _axis, _space, incr) => splits.map((v) => tickText(v, incr)) }
      : { scale: "x", grid, ticks: { show: false }, size: 0, space: 90, values: (u, splits) => splits.map(() => "") };
    const fixedStep = panel.ticks && panel.ticks.length > 1 ? Math.abs(panel.ticks[1] - panel.ticks[0]) : null;
    const yAxis = {
      scale: "y", font: FONT, stroke: "#5b6472", grid, ticks: { show: false }, size: Y_AXIS_PX, gap: 6, space: 18,
      ...(panel.ticks ? { splits: () => panel.ticks } : {}),
      values: panel.tickText
        ? (u, splits) => splits.map(panel.tickText)
        : (u, splits, _axis, _space, incr) => splits.map((v) => tickText(v, fixedStep || incr || 1)),
    };
    const stepped = uPlot.paths.stepped({ align: 1 });
    const header = document.createElement("div");
    header.className = "trace-legend";
    const title = document.createElement("strong");
    title.textContent = `${panel.title}${panel.unit ? ` (${panel.unit})` : ""}`;
    header.append(title);
    const opts = {
      width,
      height,
      padding: [first ? TAB_PX : GAP_PX / 2, RIGHT_PX, last ? 0 : GAP_PX / 2, 0],
      scales: { x: { time: false }, y: { range: panel.range ? () => [...panel.range] : autoRange(panel) } },
      axes: [xAxis, yAxis],
      series: [
        { label: "t" },
        ...panel.series.map((s) => ({
          label: s.label, stroke: s.color, width: s.width || 1.5, dash: s.dash, points: { show: false },
          ...(s.step ? { paths: stepped } : {}),
        })),
      ],
      legend: {
        show: true, live: false,
        markers: { width: 0, fill: (u, k) => panel.series[k - 1]?.color ?? "transparent" },
        mount: (u, table) => {
          header.append(table);
          u.over.append(header);
        },
      },
      cursor: {
        y: false,
        points: { show: false },
        drag: { x: false, y: false, setScale: false },
        sync: { key: this.sync.key },
        bind: { dblclick: () => null },
      },
      hooks: {
        draw: [(u) => this.drawMarkers(u, first, last)],
        ...(first ? { setCursor: [(u) => this.hover(u)] } : {}),
      },
    };
    return new uPlot(opts, [[], ...panel.series.map(() => [])], box);
  }

  redraw() {
    for (const u of this.charts) u.redraw(false, false);
  }

  setView(a, b) {
    const [lo, hi] = this.range;
    if (a === null || !(b - a < hi - lo)) {
      this.view = null;
    } else {
      const span = b - a;
      const start = Math.max(lo, Math.min(a, hi - span));
      this.view = [start, start + span];
    }
    const [min, max] = this.shown;
    if (!this.t.length) return;
    for (const u of this.charts) u.setScale("x", { min: min - this.t0, max: max - this.t0 });
  }

  // ------------------------------------------------------------------ drawing

  drawMarkers(u, first, last) {
    const ctx = u.ctx;
    const dpr = uPlot.pxRatio;
    const { left, top, width, height } = u.bbox;
    const y0 = first ? top - 4 * dpr : 0;
    const y1 = last ? top + height : u.height * dpr;
    const all = [...this.markers];
    for (const [subtask, t] of Object.entries(this.drafts)) all.push({ subtask, source: "draft", t, draggable: true });
    const handles = this.handles();
    ctx.save();
    for (const m of all) {
      if (m.t === null || m.t === undefined || !this.t.length) continue;
      const x = Math.round(u.valToPos(m.t - this.t0, "x", true)) + 0.5;
      if (x < left - dpr || x > left + width + dpr) continue;
      const color = MARKER_COLORS[m.subtask] || "#333";
      ctx.strokeStyle = color;
      ctx.globalAlpha = m.best || m.source === "draft" ? 1 : 0.55;
      ctx.lineWidth = (SOURCE_WIDTH[m.source] || 1.5) * dpr;
      ctx.setLineDash((SOURCE_DASH[m.source] || []).map((d) => d * dpr));
      ctx.beginPath();
      ctx.moveTo(x, y0);
      ctx.lineTo(x, y1);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.globalAlpha = 1;
      const isHandle = handles[m.subtask] === m.t && (m.draggable || m.source === "draft");
      if (first && isHandle) {
        const label = `${m.subtask === "driving" ? "Driving" : "Contact"} · ${m.source}`;
        ctx.font = `600 ${11 * dpr}px system-ui, sans-serif`;
        const w = ctx.measureText(label).width + 12 * dpr;
        const tabLeft = Math.min(Math.max(x - w / 2, left), left + width - w);
        ctx.fillStyle = color;
        ctx.fillRect(tabLeft, 2 * dpr, w, 18 * dpr);
        ctx.fillStyle = "#ffffff";
        ctx.textAlign = "center";
        ctx.textBaseline = "middle";
        ctx.fillText(label, tabLeft + w / 2, 11 * dpr);
      }
    }
    ctx.restore();
    if (first) this.publishHandles(u);
  }

  /** Where the handles are, in CSS px from the plot element's left edge (tests, assistive tools). */
  publishHandles(u) {
    const dx = u.over.getBoundingClientRect().left - this.el.getBoundingClientRect().left;
    const at = this.t.length
      ? Object.fromEntries(Object.entries(this.handles()).map(([k, t]) => [k, Math.round(dx + u.valToPos(t - this.t0, "x"))]))
      : {};
    const text = JSON.stringify(at);
    if (this.el.dataset.handles !== text) this.el.dataset.handles = text;
  }

  hover(u) {
    const i = u.cursor.idx;
    this.onHover(i === null || i === undefined || u.cursor.left < 0 ? null : i);
  }

  // ------------------------------------------------------------------ interaction

  /** The pointer's x in CSS px from the plot areas' left edge (the same for every panel). */
  plotX(event) {
    return event.clientX - this.charts[0].over.getBoundingClientRect().left;
  }

  tOf(x) {
    return this.charts[0].posToVal(x, "x") + this.t0;
  }

  xOf(t) {
    return this.charts[0].valToPos(t - this.t0, "x");
  }

  handleAt(x) {
    let best = null;
    let bestDist = HIT_PX + 1;
    for (const [subtask, t] of Object.entries(this.handles())) {
      const d = Math.abs(this.xOf(t) - x);
      if (d < bestDist) {
        best = subtask;
        bestDist = d;
      }
    }
    return best;
  }

  clampDraft(subtask, t) {
    const [lo, hi] = this.range;
    let value = Math.min(hi, Math.max(lo, t));
    const other = this.handles()[subtask === "driving" ? "contact" : "driving"];
    const i = nearestIndex(this.t, value);
    value = this.t[i];
    if (other !== undefined) {
      const j = nearestIndex(this.t, other);
      if (subtask === "driving" && value >= other) value = this.t[Math.max(0, j - 1)];
      if (subtask === "contact" && value <= other) value = this.t[Math.min(this.t.length - 1, j + 1)];
    }
    return value;
  }

  pointerDown(event) {
    if (!this.t.length || event.button > 0) return;
    const x = this.plotX(event);
    const subtask = this.handleAt(x);
    if (subtask) {
      this.drag = { kind: "marker", subtask }; // a handle wins over the legend it may pass under
    } else if (event.target.closest(".u-legend")) {
      return;
    } else if (this.view) {
      this.drag = { kind: "pan", x, view: [...this.view] };
    } else {
      return;
    }
    this.el.setPointerCapture(event.pointerId);
    event.preventDefault(); // no text selection, and uPlot's cursor rests while dragging
  }

  pointerMove(event) {
    if (!this.t.length) return;
    const x = this.plotX(event);
    if (this.drag && this.drag.kind === "marker") {
      const t = this.clampDraft(this.drag.subtask, this.tOf(x));
      this.drafts[this.drag.subtask] = t;
      this.redraw();
      this.onDraft(this.drag.subtask, t, false);
      return;
    }
    if (this.drag && this.drag.kind === "pan") {
      const [a, b] = this.drag.view;
      const dt = ((x - this.drag.x) / this.charts[0].over.clientWidth) * (b - a);
      this.setView(a - dt, b - dt);
      return;
    }
    this.el.style.cursor = this.handleAt(x) ? "ew-resize" : this.view ? "grab" : "crosshair";
    // uPlot's cursor follows the mouse only: a finger or pen sliding over the plot reads too.
    if (event.pointerType !== "mouse" && x >= 0 && x <= this.charts[0].over.clientWidth) this.charts[0].setCursor({ left: x, top: 1 }, true, true);
  }

  pointerUp(event) {
    const drag = this.drag;
    this.drag = null;
    if (this.el.hasPointerCapture(event.pointerId)) this.el.releasePointerCapture(event.pointerId);
    if (drag && drag.kind === "marker" && this.drafts[drag.subtask] !== undefined) {
      this.onDraft(drag.subtask, this.drafts[drag.subtask], true);
    }
    this.redraw();
  }

  wheel(event) {
    if (!this.t.length) return;
    event.preventDefault();
    const width = this.charts[0].over.clientWidth;
    const [a, b] = this.shown;
    const at = this.tOf(Math.min(width, Math.max(0, this.plotX(event))));
    const factor = event.deltaY > 0 ? 1.25 : 0.8;
    const minSpan = Math.max(0.02, (this.range[1] - this.range[0]) / 500);
    const span = Math.max(minSpan, (b - a) * factor);
    const frac = (at - a) / (b - a || 1);
    this.setView(at - frac * span, at - frac * span + span);
  }
}
