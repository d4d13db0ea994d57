// Trial review: a recorded trial's signals (F_h, F_int, v, v_ref, class probabilities, raw and
// processed labels and the truth, b, alpha, depth) with its truth / auto / manual subtask
// onsets as markers. Drag a marker (or type the time) to correct an onset: saved as a manual
// label. Below, the paper's metrics from the onsets that count.

import { act, api, dateTime, go, h, num, ordinal, setText, showError, sourceText, subtaskName, toast } from "./console-core.js";
import { MARKER_COLORS, SIGNAL_COLORS, TracePlot } from "./console-plot.js";
import { PHASE, SUBTASKS, SUBTASK_UNKNOWN } from "./generated/wire.js";

const FIELDS = "seq,t_s,f_h_n,f_int_n,v_mps,v_ref_mps,p_idle,p_driving,p_contact,raw_label,label,truth,b_nspm,alpha,depth_m,phase";
const MAX_POINTS = 6000;
const TARGET_PHASE = PHASE.TARGET;
const AUTHOR_KEY = "phrilab.reviewAuthor";
const SUBTASK_TICKS = Object.fromEntries([[SUBTASK_UNKNOWN, "?"], ...SUBTASKS.map((name, code) => [code, name[0].toUpperCase() + name.slice(1)])]);

const PANELS = [
  { title: "Forces", unit: "N", weight: 1.3, series: [
    { key: "f_h_n", label: "F_h human", color: SIGNAL_COLORS.f_h_n },
    { key: "f_int_n", label: "F_int interaction", color: SIGNAL_COLORS.f_int_n }] },
  { title: "Velocity", unit: "mm/s", weight: 1.2, series: [
    { key: "v_mmps", label: "v", color: "#1f6feb" },
    { key: "v_ref_mmps", label: "v_ref", color: "#bf8700", dash: [5, 3] }] },
  { title: "Class probabilities", unit: "", weight: 0.9, range: [-0.05, 1.05], ticks: [0, 0.5, 1], series: [
    { key: "p_idle", label: "Idle", color: "#6e7781" },
    { key: "p_driving", label: "Driving", color: MARKER_COLORS.driving },
    { key: "p_contact", label: "Contact", color: MARKER_COLORS.contact }] },
  { title: "Labels", unit: "", weight: 1.1, range: [-1.3, 2.6], ticks: [0, 1, 2], tickText: (v) => SUBTASK_TICKS[v] ?? "", series: [
    { key: "truth", label: "truth", color: "#2da44e", step: true, offset: 0.14, width: 2 },
    { key: "label", label: "processed", color: "#1f6feb", step: true, width: 2 },
    { key: "raw_label", label: "raw", color: "#bf8700", step: true, offset: -0.14 }] },
  { title: "Damping b", unit: "N s/m", weight: 0.8, minSpan: 20, series: [{ key: "b_nspm", label: "b", color: "#8c4f00" }] },
  { title: "Order α", unit: "", weight: 0.7, minSpan: 0.1, series: [{ key: "alpha", label: "α", color: "#6639ba" }] },
  { title: "Depth", unit: "mm", weight: 0.8, minSpan: 1, series: [{ key: "depth_mm", label: "depth", color: "#57606a" }] },
];

const METRICS = [
  ["mean_f_h_driving_n", "Mean human force, Driving (F_h^ave)", "N", 1, 2],
  ["mean_v_driving_mps", "Mean velocity, Driving (v_ave)", "mm/s", 1e3, 1],
  ["effort_driving_j", "Effort, Driving (E_h^tot)", "J", 1, 3],
  ["peak_osc_amplitude_contact_mps", "Peak oscillation, Contact (A_f^max)", "mm/s", 1e3, 3],
  ["peak_osc_frequency_contact_hz", "Frequency of that peak", "Hz", 1, 1],
  ["duration_driving_s", "Driving duration", "s", 1, 3],
  ["duration_contact_s", "Contact duration (to the target)", "s", 1, 3],
];

export function mount(root, params) {
  const page = new ReviewPage(root);
  page.start(params[0] ? Number(params[0]) : null);
  return page;
}

class ReviewPage {
  constructor(root) {
    this.root = root;
    this.trial = null;
    this.session = null;
    this.labels = null;
    this.t = [];
    this.t0 = 0;
    this.cols = {};
    this.drafts = {};
    this.loadToken = 0;
    this.build();
  }

  build() {
    this.sessionSelect = h("select", { id: "rv-session", "aria-label": "Session" });
    this.trialSelect = h("select", { id: "rv-trial", "aria-label": "Trial" });
    this.prev = h("button", { type: "button", id: "rv-prev", title: "Previous trial ([)" }, "◀ ", h("kbd", "["));
    this.next = h("button", { type: "button", id: "rv-next", title: "Next trial (])" }, h("kbd", "]"), " ▶");
    this.title = h("h2", { id: "rv-title" }, "No trial chosen");
    this.facts = h("p.muted", { id: "rv-facts" });
    this.plotBox = h("div", { id: "rv-plot", role: "img", "aria-label": "Signals of the trial; drag an onset marker to correct it" });
    this.readout = h("div.readout", { id: "rv-readout" }, "Point at the plot to read values. Wheel: zoom · drag: pan · double-click: all.");
    this.author = h("input", { id: "rv-author", maxLength: 128, placeholder: "initials", value: localStorage.getItem(AUTHOR_KEY) || "" });
    this.autoButton = h("button", { type: "button", id: "rv-auto" }, "Suggest auto onsets");
    this.onsetRows = {};
    const onsetBox = h("div.onsets", { id: "rv-onsets" });
    for (const subtask of ["driving", "contact"]) {
      const input = h("input", { type: "number", step: 0.001, id: `rv-${subtask}-input`, "aria-label": `${subtask} onset, s since arm` });
      const save = h("button.primary", { type: "button", id: `rv-${subtask}-save`, disabled: true }, "Save");
      const revert = h("button", { type: "button", id: `rv-${subtask}-revert`, disabled: true }, "Revert");
      const best = h("span.best", { id: `rv-${subtask}-best` }, "–");
      const list = h("ul.label-list", { id: `rv-${subtask}-labels` });
      input.addEventListener("input", () => {
        const rel = Number(input.value);
        if (input.value === "" || !Number.isFinite(rel)) return;
        this.setDraft(subtask, rel + this.t0, false);
      });
      input.addEventListener("keydown", (event) => {
        if (event.key === "Enter") {
          event.preventDefault();
          this.saveDraft(subtask);
        }
      });
      save.addEventListener("click", () => this.saveDraft(subtask));
      revert.addEventListener("click", () => this.setDraft(subtask, null));
      this.onsetRows[subtask] = { input, save, revert, best, list };
      onsetBox.append(h("div.onset-row", { dataset: { subtask } },
        h("div.onset-name", h("span.swatch", { style: { background: MARKER_COLORS[subtask] } }), subtask === "driving" ? "Driving onset" : "Contact onset"),
        h("div.onset-best", h("span.muted", "counts: "), best),
        h("label.inline", input, h("span.muted", "s since arm")), save, revert, list));
    }
    this.metricsBody = h("tbody", { id: "rv-metrics" });
    this.metricsNote = h("p.muted.small", { id: "rv-metrics-note" });
    this.plot = new TracePlot(this.plotBox, {
      panels: PANELS,
      onDraft: (subtask, t, final) => this.setDraft(subtask, t, final),
      onHover: (i) => this.hover(i),
    });
    this.root.append(
      h("div.page-head.review-head",
        h("div", h("h1", "Trial review")),
        h("div.inline", this.sessionSelect, this.trialSelect, this.prev, this.next)),
      h("section.card.review-card",
        h("div.review-title", h("div", this.title, this.facts)),
        this.readout,
        h("div.plot-box", this.plotBox),
        h("p.muted.small", "Markers: solid thin = truth, dotted = auto, solid thick = manual, dashed = not saved yet. The tab on top marks the onset that counts; drag it to correct it.")),
      h("div.review-lower",
        h("section.card",
          h("div.card-title", h("strong", "Subtask onsets"), h("label.inline", h("span.muted", "author"), this.author), this.autoButton),
          onsetBox),
        h("section.card",
          h("div.card-title", h("strong", "Metrics (paper, Sec. 4.2)")),
          h("table.table.metrics", h("tbody", this.metricsBody)),
          this.metricsNote)));
    this.sessionSelect.addEventListener("change", () => this.pickSession(Number(this.sessionSelect.value)));
    this.trialSelect.addEventListener("change", () => go(`#/review/${this.trialSelect.value}`));
    this.prev.addEventListener("click", () => this.step(-1));
    this.next.addEventListener("click", () => this.step(1));
    this.author.addEventListener("change", () => localStorage.setItem(AUTHOR_KEY, this.author.value.trim()));
    this.autoButton.addEventListener("click", () => this.suggest());
  }

  async start(trialId) {
    let sessions = [];
    try {
      sessions = (await api("GET", "/sessions?limit=1000", undefined, { what: "Loading sessions" })).data.reverse();
    } catch (err) {
      showError(err);
    }
    this.sessionSelect.replaceChildren(h("option", { value: "" }, sessions.length ? "Session…" : "No sessions yet"),
      ...sessions.map((s) => h("option", { value: s.id }, `#${s.id} ${s.participant_code} · ${s.protocol_name} · ${s.status}`)));
    if (trialId) {
      await this.load(trialId);
      return;
    }
    const withData = sessions.find((s) => s.n_completed > 0) || sessions[0];
    if (withData) await this.pickSession(withData.id);
    else this.empty("No recorded trials yet: run a session first.");
  }

  empty(text) {
    setText(this.title, "No trial chosen");
    setText(this.facts, text);
    this.plot.setData([], {});
    this.plot.setMarkers([]);
  }

  async pickSession(sessionId) {
    if (!sessionId) return;
    const what = `Loading session ${sessionId}`;
    try {
      this.session = await api("GET", `/sessions/${sessionId}`, undefined, { what });
    } catch (err) {
      showError(err);
      return;
    }
    this.renderTrialSelect();
    const first = this.session.trials.find((t) => t.n_samples > 0);
    if (first) go(`#/review/${first.id}`);
    else this.empty(`Session ${sessionId} has no recorded trials yet.`);
  }

  renderTrialSelect() {
    const s = this.session;
    this.sessionSelect.value = s ? String(s.id) : "";
    this.trialSelect.replaceChildren(...(s ? s.trials : []).map((t) => h("option", { value: t.id, disabled: !t.n_samples },
      `${t.slot + 1}${t.attempt > 1 ? `·${t.attempt}` : ""} ${t.condition_name} · ${t.status}${t.invalid ? " · invalid" : ""}`)));
    if (this.trial) this.trialSelect.value = String(this.trial.id);
  }

  async load(trialId) {
    const token = ++this.loadToken;
    const what = `Loading trial ${trialId}`;
    let trial;
    let samples;
    let labels;
    try {
      [trial, samples, labels] = await Promise.all([
        api("GET", `/trials/${trialId}`, undefined, { what }),
        api("GET", `/trials/${trialId}/samples?fields=${FIELDS}&max_points=${MAX_POINTS}`, undefined, { what: `Loading the samples of trial ${trialId}` }),
        api("GET", `/trials/${trialId}/labels`, undefined, { what: `Loading the labels of trial ${trialId}` }),
      ]);
    } catch (err) {
      showError(err);
      this.empty(err.message);
      return;
    }
    if (token !== this.loadToken) return;
    this.trial = trial;
    if (!this.session || this.session.id !== trial.session_id) {
      try {
        this.session = await api("GET", `/sessions/${trial.session_id}`, undefined, { what: `Loading session ${trial.session_id}` });
      } catch (err) {
        showError(err);
      }
    }
    this.renderTrialSelect();
    setText(this.title, `Trial ${trial.slot + 1} · ${trial.condition_name}${trial.attempt > 1 ? ` · attempt ${trial.attempt}` : ""}`);
    setText(this.facts, [
      this.session ? `participant ${this.session.participant_code}, session #${this.session.id}` : `session #${trial.session_id}`,
      trial.status, trial.incomplete_reason ? `INCOMPLETE: ${trial.incomplete_reason}` : null,
      `source: ${sourceText(trial.subtask_source)}`,
      trial.invalid ? `invalid (${trial.invalid_reason})` : null,
      `${trial.n_samples} samples${samples.stride > 1 ? ` (every ${ordinal(samples.stride)} shown)` : ""}`,
      trial.n_gaps ? `${trial.n_gaps} gaps` : null, trial.simulated ? "simulated" : null,
      trial.started_at ? dateTime(trial.started_at) : null, `id ${trial.id}`,
    ].filter(Boolean).join(" · "));
    const c = samples.columns;
    this.t = c.t_s;
    this.t0 = c.t_s.length ? c.t_s[0] : 0;
    this.seq = c.seq;
    const times = (col, k) => col.map((x) => (x === null ? null : x * k));
    this.cols = {
      ...c,
      v_mmps: times(c.v_mps, 1e3),
      v_ref_mmps: times(c.v_ref_mps, 1e3),
      depth_mm: times(c.depth_m, 1e3),
    };
    const reached = c.phase.findIndex((p) => p >= TARGET_PHASE);
    this.targetT = reached >= 0 ? c.t_s[reached] : null;
    this.drafts = {};
    this.plot.drafts = {};
    this.plot.setData(this.t, this.cols);
    this.applyLabels(labels);
    this.loadMetrics();
  }

  applyLabels(labels) {
    this.labels = labels;
    const markers = [];
    for (const label of labels.labels) {
      const t = label.onset_t_s ?? this.timeOfSeq(label.onset_seq);
      const best = labels.best[label.subtask] && labels.best[label.subtask].id === label.id;
      markers.push({ subtask: label.subtask, source: label.source, t, best, draggable: best, id: label.id });
    }
    if (this.targetT !== null) markers.push({ subtask: "target", source: "truth", t: this.targetT, best: false, draggable: false });
    this.plot.setMarkers(markers);
    for (const subtask of ["driving", "contact"]) this.renderOnset(subtask);
  }

  timeOfSeq(seq) {
    if (seq === null || seq === undefined || !this.seq) return null;
    const i = this.seq.findIndex((s) => s >= seq);
    return i >= 0 ? this.t[i] : null;
  }

  renderOnset(subtask) {
    const row = this.onsetRows[subtask];
    const labels = this.labels ? this.labels.labels.filter((l) => l.subtask === subtask) : [];
    const best = this.labels ? this.labels.best[subtask] : null;
    const draft = this.drafts[subtask];
    const bestT = best ? best.onset_t_s ?? this.timeOfSeq(best.onset_seq) : null;
    setText(row.best, best ? `${num(bestT - this.t0, 3)} s · ${best.source}${best.author ? ` (${best.author})` : ""}` : "none yet");
    if (document.activeElement !== row.input) {
      const shown = draft !== undefined ? draft : bestT;
      row.input.value = shown === null || shown === undefined ? "" : (shown - this.t0).toFixed(3);
    }
    row.save.disabled = draft === undefined;
    row.revert.disabled = draft === undefined;
    row.input.dataset.dirty = draft === undefined ? "" : "1";
    row.list.replaceChildren(...labels.map((l) => {
      const t = l.onset_t_s ?? this.timeOfSeq(l.onset_seq);
      const del = l.source === "manual"
        ? h("button.link.small", { type: "button", title: "Delete this manual label", onclick: () => this.remove(l) }, "delete")
        : null;
      return h("li", { dataset: { source: l.source, best: best && best.id === l.id ? "1" : "" } },
        h("span.src", l.source), ` ${num(t - this.t0, 3)} s`, l.author ? h("span.muted", ` · ${l.author}`) : null,
        best && best.id === l.id ? h("span.counts", " ✓ counts") : null, del ? " " : null, del);
    }));
  }

  setDraft(subtask, t, final = false) {
    if (t === null || t === undefined) delete this.drafts[subtask];
    else this.drafts[subtask] = t;
    this.plot.setDraft(subtask, t);
    this.renderOnset(subtask);
    if (final) this.onsetRows[subtask].save.focus();
  }

  async saveDraft(subtask) {
    const t = this.drafts[subtask];
    if (t === undefined || !this.trial) return;
    const author = this.author.value.trim();
    if (author) localStorage.setItem(AUTHOR_KEY, author);
    const what = `Saving the ${subtask} onset of trial ${this.trial.slot + 1}`;
    const body = { subtask, onset_t_s: t, ...(author ? { author } : {}) };
    const labels = await act(what, () => api("POST", `/trials/${this.trial.id}/labels`, body, { what }), { button: this.onsetRows[subtask].save });
    if (!labels) return;
    delete this.drafts[subtask];
    this.plot.setDraft(subtask, null);
    this.applyLabels(labels);
    toast("ok", `${subtask === "driving" ? "Driving" : "Contact"} onset saved at ${num(t - this.t0, 3)} s (manual).`);
    this.loadMetrics();
  }

  async remove(label) {
    const what = `Deleting manual label ${label.id}`;
    const labels = await act(what, () => api("DELETE", `/trials/${this.trial.id}/labels/${label.id}`, undefined, { what }));
    if (!labels) return;
    this.applyLabels(labels);
    toast("ok", "Manual label deleted: the next best source counts again.");
    this.loadMetrics();
  }

  async suggest() {
    if (!this.trial) return;
    const what = `Suggesting onsets for trial ${this.trial.slot + 1}`;
    const result = await act(what, () => api("POST", `/trials/${this.trial.id}/labels/auto`, undefined, { what }), { button: this.autoButton });
    if (!result) return;
    this.applyLabels(result.labels);
    const found = ["driving", "contact"].map((k) => `${k} ${result.suggested[k] === null ? "not found" : `${num(result.suggested[k] - this.t0, 3)} s`}`);
    toast("ok", `Auto onsets: ${found.join(", ")}.`);
    this.loadMetrics();
  }

  async loadMetrics() {
    if (!this.trial) return;
    const trialId = this.trial.id;
    try {
      const m = await api("GET", `/trials/${trialId}/metrics`, undefined, { what: "Metrics" });
      if (!this.trial || this.trial.id !== trialId) return;
      this.metricsBody.replaceChildren(...METRICS.map(([key, label, unit, k, digits]) => h("tr", { dataset: { key } },
        h("th", label), h("td.num", num(m.metrics[key] * k, digits)), h("td.unit", unit))));
      const excluded = m.excluded_reason ? ` Excluded from analysis: ${m.excluded_reason}.` : "";
      const incomplete = m.complete ? "" : `Incomplete trial (${m.incomplete_reason}): `;
      setText(this.metricsNote, `${incomplete}Onsets used: Driving ${m.sources.driving}, Contact ${m.sources.contact}; Contact ends at the target (${num(m.onsets.target - this.t0, 3)} s).${excluded}`);
    } catch (err) {
      // Not computable (no labels, never reached the target): the reason, in place.
      this.metricsBody.replaceChildren(h("tr", h("td.empty", { colSpan: 3 }, err.message)));
      setText(this.metricsNote, "");
      if (err.status >= 500 || err.status === 0) showError(err);
    }
  }

  hover(i) {
    if (i === null || i === undefined || !this.t.length) {
      setText(this.readout, "Point at the plot to read values. Wheel: zoom · drag: pan · double-click: all.");
      return;
    }
    const c = this.cols;
    setText(this.readout, [
      `t ${num(this.t[i] - this.t0, 3)} s`,
      `F_h ${num(c.f_h_n[i], 2)} N`, `F_int ${num(c.f_int_n[i], 2)} N`,
      `v ${num(c.v_mmps[i], 1)} mm/s`, `v_ref ${num(c.v_ref_mmps[i], 1)}`,
      `label ${subtaskName(c.label[i])}`, `truth ${subtaskName(c.truth[i])}`,
      `b ${num(c.b_nspm[i], 0)}`, `α ${num(c.alpha[i], 2)}`, `depth ${num(c.depth_mm[i], 2)} mm`,
    ].join(" · "));
  }

  step(delta) {
    if (!this.session || !this.trial) return;
    const list = this.session.trials.filter((t) => t.n_samples > 0);
    const i = list.findIndex((t) => t.id === this.trial.id);
    const next = list[i + delta];
    if (next) go(`#/review/${next.id}`);
  }

  onKey(event) {
    if (event.key === "[") {
      this.step(-1);
      return true;
    }
    if (event.key === "]") {
      this.step(1);
      return true;
    }
    return false;
  }

  onReconnect() {
    if (this.trial) this.load(this.trial.id);
  }

  unmount() {
    this.plot.destroy();
  }
}

