// Session runner: choose a participant and a protocol, start the session, and run its trials:
// the queue with each attempt's state, arm (guarded), end, abort, redo, mark invalid, notes; the
// trial now (phase, subtask, depth, timer) and a mirror of the participant's prompt page.

import {
  act, api, ask, clock, dateTime, go, h, num, PHASE_TEXT, setAttr, setText, showError, sourceText, subtaskName, toast,
} from "./console-core.js";
import {
  CONTROLLER_PROCESS, EVENT_KIND, FINISHED_TRIAL, MESSAGE, PHASE, PHASES, SAFETY_FLAGS, TRIAL_STATUS, UNFINISHED_TRIAL,
} from "./generated/wire.js";

const ARM_CONFIRM_MS = 5000;
const ACTIVE = new Set(UNFINISHED_TRIAL);
const FINISHED = new Set(FINISHED_TRIAL);
const LOG_LINES = 60;
const DRIFT_MS = 2000;
const CONFIRM_HINT = "A arm (press twice) · E end · X abort · ? all keys";
const PHASE_TONE = {
  none: "idle", homing: "warn", armed: "go", driving: "live", contact: "live", target: "retract",
  retracted: "ok", done: "ok", aborted: "idle", faulted: "danger",
};

/** 0-based slots as the operator reads them: "slot 5", "slots 2, 5". */
export function slotList(slots) {
  return `${slots.length === 1 ? "slot" : "slots"} ${slots.map((s) => s + 1).join(", ")}`;
}

export function mount(root, params) {
  const page = new SessionPage(root, params);
  page.start();
  return page;
}

class SessionPage {
  constructor(root, params) {
    this.root = root;
    this.params = params;
    this.detail = null; // SessionDetail of the session shown
    this.selectedId = null;
    this.armPending = null; // {trialId, until, timer}
    this.snapshot = null;
    this.log = [];
    this.view = null;
  }

  // ------------------------------------------------------------------ choosing a session

  async start() {
    const [first, second] = this.params;
    if (first && first !== "new" && /^\d+$/.test(first)) {
      await this.open(Number(first));
      return;
    }
    if (first !== "new") {
      try {
        const active = await api("GET", "/sessions/active", undefined, { what: "Finding the active session" });
        this.show(active);
        return;
      } catch (err) {
        if (err.status !== 404) showError(err);
      }
    }
    await this.chooser(first === "new" ? decodeURIComponent(second || "") : "");
  }

  async open(sessionId) {
    const what = `Loading session ${sessionId}`;
    try {
      this.show(await api("GET", `/sessions/${sessionId}`, undefined, { what }));
    } catch (err) {
      showError(err);
      await this.chooser("");
    }
  }

  async chooser(code) {
    this.detail = null;
    this.view = null;
    const participant = h("select", { id: "s-participant", required: true });
    const protocol = h("select", { id: "s-protocol", required: true });
    const notes = h("input", { id: "s-notes", maxLength: 10000, placeholder: "optional" });
    const create = h("button.primary", { type: "submit", id: "s-create" }, "Create session");
    const error = h("p.form-error", { role: "alert" });
    const sessions = h("tbody");
    const consentNote = h("p.note", { hidden: true });
    const form = h("form.card.editor", { id: "session-form", novalidate: true },
      h("h2", "New session"),
      h("label.field", h("span", "Participant"), participant),
      consentNote,
      h("label.field", h("span", "Protocol"), protocol),
      h("label.field", h("span", "Notes"), notes),
      error,
      h("div.form-buttons", create));
    this.root.replaceChildren(
      h("div.page-head", h("h1", "Session"), h("p.muted", "No session is running on this station. Create one, or open an earlier one.")),
      h("div.split",
        form,
        h("section.card.list-card", h("div.toolbar", h("strong", "Sessions")),
          h("div.scroll", h("table.table.selectable", { id: "sessions-table" },
            h("thead", h("tr", h("th", "#"), h("th", "Participant"), h("th", "Protocol"), h("th", "Status"), h("th", "Done"), h("th", "Created"))),
            sessions)))));
    let people = [];
    try {
      const [ps, prs, ss] = await Promise.all([
        api("GET", "/participants?limit=1000", undefined, { what: "Loading participants" }),
        api("GET", "/protocols?limit=1000", undefined, { what: "Loading protocols" }),
        api("GET", "/sessions?limit=1000", undefined, { what: "Loading sessions" }),
      ]);
      people = ps.data;
      participant.replaceChildren(h("option", { value: "" }, people.length ? "Choose a participant…" : "No participants yet (Participants page)"),
        ...people.map((p) => h("option", { value: p.id, selected: p.code === code }, `${p.code}${p.consented_at ? "" : "  (no consent recorded)"}`)));
      protocol.replaceChildren(h("option", { value: "" }, prs.data.length ? "Choose a protocol…" : "No protocols yet (Protocols page)"),
        ...prs.data.map((p) => h("option", { value: p.id }, `${p.name} · ${p.n_slots} trials · ${p.order_policy}`)));
      if (prs.data.length === 1) protocol.value = String(prs.data[0].id);
      const rows = [...ss.data].reverse();
      sessions.replaceChildren(...rows.map((s) => h("tr", {
        tabIndex: 0,
        dataset: { id: s.id },
        onclick: () => go(`#/session/${s.id}`),
        onkeydown: (e) => { if (e.key === "Enter") go(`#/session/${s.id}`); },
      }, h("td.num", s.id), h("td.code", s.participant_code), h("td", s.protocol_name),
      h("td", badge(s.status)), h("td.num", `${s.n_completed}/${s.n_slots}`), h("td", dateTime(s.created_at)))));
      if (!rows.length) sessions.append(h("tr", h("td.empty", { colSpan: 6 }, "No sessions yet.")));
    } catch (err) {
      showError(err);
    }
    const checkConsent = () => {
      const p = people.find((x) => String(x.id) === participant.value);
      consentNote.hidden = !p || Boolean(p.consented_at);
      setText(consentNote, p && !p.consented_at ? `${p.code} has no consent recorded: record it on the Participants page before the session starts.` : "");
    };
    participant.addEventListener("change", checkConsent);
    checkConsent();
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      setText(error, "");
      if (!participant.value || !protocol.value) {
        setText(error, "Choose a participant and a protocol.");
        return;
      }
      const body = { participant_id: Number(participant.value), protocol_id: Number(protocol.value), notes: notes.value.trim() || null };
      const created = await act("Creating the session", () => api("POST", "/sessions", body, { what: "Creating the session" }), { button: create });
      if (!created) return;
      toast("ok", `Session ${created.id} created for ${created.participant_code}: ${created.n_slots} trials, order drawn.`);
      history.replaceState(null, "", `#/session/${created.id}`);
      this.show(created);
    });
    (code ? protocol : participant).focus();
  }

  // ------------------------------------------------------------------ the runner

  show(detail) {
    const fresh = !this.view || !this.detail || this.detail.id !== detail.id;
    this.detail = detail;
    if (!this.view) this.build();
    if (fresh) this.loadLog(detail.id);
    if (!this.selectedId || !this.trial(this.selectedId)) {
      const active = detail.trials.find((t) => ACTIVE.has(t.status));
      this.selectedId = active ? active.id : detail.next_trial_id || (detail.trials[0] && detail.trials[0].id);
    }
    this.render();
  }

  trial(id) {
    return this.detail ? this.detail.trials.find((t) => t.id === id) : undefined;
  }

  build() {
    const v = {};
    v.summary = h("p.summary", { id: "s-summary" });
    v.pause = h("button", { type: "button", id: "s-pause" });
    v.startSession = h("button.primary", { type: "button", id: "s-start" }, "Start session");
    v.complete = h("button", { type: "button", id: "s-complete" }, "Complete session…");
    v.abortSession = h("button.danger-outline", { type: "button", id: "s-abort-session" }, "Abort session…");
    v.other = h("button.link", { type: "button", id: "s-other" }, "Other session");
    v.queue = h("tbody", { id: "queue" });
    v.queueHead = h("p.muted.small");

    v.phase = h("div.phase-word", { id: "now-phase" }, "–");
    v.nowLine = h("p.now-line", { id: "now-line" });
    v.subtask = h("span.subtask", { id: "now-subtask" }, "–");
    v.fill = h("div.depth-fill");
    v.depthText = h("span.depth-text", { id: "now-depth" }, "–");
    v.timer = h("span.timer", { id: "now-timer" }, "–:––.–");
    v.source = h("select", { id: "arm-source", title: "Subtask source for the next trial" });
    v.source.addEventListener("focus", () => this.loadSources());

    v.mirror = h("div.mirror", { id: "mirror", dataset: { screen: "waiting" } },
      h("div.mirror-title", { id: "mirror-title" }, ""),
      h("div.mirror-bar", { hidden: true }, h("div.mirror-fill")),
      h("div.mirror-detail", { id: "mirror-detail" }, ""),
      h("div.mirror-trial", { id: "mirror-trial" }, ""));

    v.mirrorTitle = h("strong", { id: "mirror-head" }, "Participant sees");
    v.mirrorWarn = h("p.mirror-warn", { id: "mirror-warn", hidden: true, role: "alert" },
      "No prompt page is open: the participant sees nothing. Open /prompt on the participant's screen.");
    v.arm = h("button.primary.big", { type: "button", id: "arm", title: "Arm the next trial (A, then A or Enter)" }, "Arm next");
    v.end = h("button.big", { type: "button", id: "end", title: "End the running trial now (E)" }, "End ", h("kbd", "E"));
    v.abort = h("button.danger.big", { type: "button", id: "abort", title: "Abort the trial (X)" }, "Abort ", h("kbd", "X"));
    v.confirmLine = h("div.confirm-line", { id: "arm-confirm", role: "status" }, CONFIRM_HINT);

    v.selTitle = h("h2", { id: "sel-title" }, "Selected trial");
    v.selFacts = h("p.muted", { id: "sel-facts" });
    v.redo = h("button", { type: "button", id: "redo", title: "Redo the selected trial (D)" }, "Redo… ", h("kbd", "D"));
    v.invalid = h("button", { type: "button", id: "invalidate", title: "Mark the selected trial invalid (I)" }, "Mark invalid… ", h("kbd", "I"));
    v.review = h("button", { type: "button", id: "open-review", title: "Open its review (O)" }, "Review ", h("kbd", "O"));
    v.note = h("textarea", { id: "note", rows: 2, maxLength: 10000, placeholder: "Note on the selected trial (N)" });
    v.saveNote = h("button", { type: "button", id: "save-note" }, "Save note");
    v.log = h("ol.log", { id: "event-log" });

    this.root.replaceChildren(
      h("div.page-head.session-head",
        h("h1", "Session"), v.summary,
        h("div.head-buttons", v.startSession, v.pause, v.complete, v.abortSession, v.other)),
      h("div.runner",
        h("section.card.queue-card",
          h("div.toolbar", h("strong", "Trial queue"), v.queueHead),
          h("div.scroll", h("table.table.selectable.queue",
            h("thead", h("tr", h("th", "#"), h("th", "Cond."), h("th", "Status"), h("th", "Samples"), h("th", ""))),
            v.queue))),
        h("div.runner-main",
          h("div.now-row",
            h("section.card.now-card",
              v.phase, v.nowLine,
              h("div.now-facts",
                h("div", h("span.label", "Subtask"), v.subtask),
                h("div", h("span.label", "Trial time"), v.timer)),
              h("div.depth", h("div.depth-bar", v.fill), v.depthText)),
            h("section.card.mirror-card", h("div.card-title", v.mirrorTitle, h("a.small", { href: "/prompt", target: "_blank", rel: "noopener" }, "open ↗")), v.mirrorWarn, v.mirror)),
          h("section.card.actions",
            h("div.action-row", v.arm, v.end, v.abort, v.confirmLine, v.source)),
          h("div.lower-row",
            h("section.card.selected-card",
              v.selTitle, v.selFacts,
              h("div.action-row", v.redo, v.invalid, v.review),
              h("div.note-row", v.note, v.saveNote)),
            h("section.card.log-card", h("div.card-title", h("strong", "Events")), v.log)))));

    v.arm.addEventListener("click", () => this.arm());
    v.end.addEventListener("click", () => this.end());
    v.abort.addEventListener("click", () => this.abort());
    v.redo.addEventListener("click", () => this.redo());
    v.invalid.addEventListener("click", () => this.invalidate());
    v.review.addEventListener("click", () => this.openReview());
    v.saveNote.addEventListener("click", () => this.saveNote());
    v.startSession.addEventListener("click", () => this.sessionAction("start"));
    v.pause.addEventListener("click", () => this.sessionAction(this.detail.status === "paused" ? "resume" : "pause"));
    v.complete.addEventListener("click", () => this.sessionAction("complete"));
    v.abortSession.addEventListener("click", () => this.sessionAction("abort"));
    v.other.addEventListener("click", () => go("#/session/new"));
    this.view = v;
  }

  /** The source menu: the default in words (the active model, else the simulation's ground
   * truth), the active model by name, rules, and ground truth only on a simulated station. */
  async loadSources() {
    const v = this.view;
    const d = this.detail;
    if (!v || !d) return;
    let model = null;
    try {
      const models = await api("GET", "/models", undefined, { what: "Loading the models" });
      model = (models.data || []).find((m) => m.active) || null;
    } catch (err) {
      if (err.status !== 404) showError(err);
    }
    this.activeModel = model;
    const modelText = model ? `model ${model.name} sha256:${model.sha256.slice(0, 12)}` : null;
    const options = [["", `Source: default (${modelText || (d.simulated ? "simulation ground truth" : "none: choose one")})`]];
    if (model) options.push(["model", `Source: ${modelText}`]);
    if (d.simulated) options.push(["oracle", "Source: simulation ground truth"]);
    options.push(["rules", "Source: rules"]);
    const chosen = v.source.value;
    v.source.replaceChildren(...options.map(([value, text]) => h("option", { value }, text)));
    v.source.value = options.some(([value]) => value === chosen) ? chosen : "";
  }

  render() {
    const d = this.detail;
    const v = this.view;
    if (!d || !v) return;
    if (!v.source.options.length) this.loadSources();
    setText(v.summary, `#${d.id} · ${d.participant_code} · ${d.protocol_name} · ${d.status} · ${d.n_completed} of ${d.n_slots} done${d.simulated ? " · simulated" : ""}`);
    setAttr(v.summary, "title", `Session ${d.id}: participant ${d.participant_code}, protocol ${d.protocol_name}, ${d.status}`);
    v.startSession.hidden = d.status !== "planned";
    v.pause.hidden = !(d.status === "running" || d.status === "paused");
    setText(v.pause, d.status === "paused" ? "Resume session" : "Pause session");
    v.complete.hidden = !(d.status === "running" || d.status === "paused");
    v.abortSession.hidden = !["planned", "running", "paused"].includes(d.status);
    setText(v.queueHead, `${d.trials.length} attempts, ${d.n_slots} slots`);
    this.renderQueue();
    this.renderSelected();
    this.renderButtons();
  }

  renderQueue() {
    const d = this.detail;
    const v = this.view;
    const scroll = v.queue.closest(".scroll");
    const top = scroll ? scroll.scrollTop : 0;
    const rows = [...d.trials].sort((a, b) => a.slot - b.slot || a.attempt - b.attempt);
    v.queue.replaceChildren(...rows.map((t) => {
      const marks = [];
      if (t.invalid) marks.push(h("span.mark.bad", { title: `invalid: ${t.invalid_reason || ""}` }, "invalid"));
      if (t.notes) marks.push(h("span.mark", { title: t.notes }, "note"));
      if (t.id === d.next_trial_id) marks.push(h("span.mark.next", "next"));
      return h("tr", {
        dataset: { id: t.id, slot: t.slot, status: t.status },
        class: [t.id === this.selectedId ? "selected" : "", t.latest ? "" : "superseded", ACTIVE.has(t.status) ? "active" : ""].filter(Boolean).join(" "),
        tabIndex: -1,
        onclick: () => this.select(t.id),
        ondblclick: () => this.openReview(t.id),
      },
      h("td.num", `${t.slot + 1}${t.attempt > 1 ? `·${t.attempt}` : ""}`),
      h("td.code", t.condition_name),
      h("td", badge(t.status)),
      h("td.num", t.n_samples ? String(t.n_samples) : "–"),
      h("td.marks", marks));
    }));
    if (scroll) scroll.scrollTop = top;
  }

  renderSelected() {
    const v = this.view;
    const t = this.trial(this.selectedId);
    if (!t) {
      setText(v.selTitle, "No trial selected");
      setText(v.selFacts, "");
      v.note.value = "";
      return;
    }
    setText(v.selTitle, `Trial ${t.slot + 1} · ${t.condition_name}${t.attempt > 1 ? ` · attempt ${t.attempt}` : ""}`);
    const facts = [t.status, t.n_samples ? `${t.n_samples} samples` : null, t.n_gaps ? `${t.n_gaps} gaps` : null,
      t.subtask_source ? `source: ${sourceText(t.subtask_source)}` : null,
      t.incomplete_reason ? `incomplete (${t.incomplete_reason})` : null,
      t.run_index ? `run ${t.run_index}` : null,
      t.invalid ? `invalid (${t.invalid_reason})` : null, t.latest ? null : "superseded by a newer attempt",
      t.started_at ? `armed ${dateTime(t.started_at)}` : null].filter(Boolean);
    setText(v.selFacts, facts.join(" · "));
    if (document.activeElement !== v.note && v.note.dataset.trial !== String(t.id)) {
      v.note.value = t.notes || "";
      v.note.dataset.trial = String(t.id);
    }
  }

  renderButtons() {
    const d = this.detail;
    const v = this.view;
    const active = d.trials.find((t) => ACTIVE.has(t.status));
    const next = this.trial(d.next_trial_id);
    v.arm.disabled = !(d.status === "running" && next && !active);
    v.arm.replaceChildren(next ? `Arm trial ${next.slot + 1} · ${next.condition_name} ` : "Arm next ", h("kbd", "A"));
    v.end.disabled = !(active && active.status === "running");
    v.abort.disabled = !active;
    const sel = this.trial(this.selectedId);
    const sessionActive = d.status === "running" || d.status === "paused";
    // A slot without a valid attempt is re-queued by the server: Redo then takes that attempt.
    const queued = sel && d.trials.some((t) => t.slot === sel.slot && t.attempt === sel.attempt + 1 && t.status === "pending");
    v.redo.disabled = !(sel && FINISHED.has(sel.status) && (sel.latest || queued) && sessionActive);
    v.invalid.disabled = !(sel && !sel.invalid && sel.status !== "pending");
    v.review.disabled = !(sel && sel.n_samples > 0);
    v.note.disabled = !sel;
    v.saveNote.disabled = !sel;
  }

  renderNow(snap) {
    const v = this.view;
    const d = this.detail;
    if (!v || !d) return;
    const lv = snap.live || {};
    const trial = snap.trial && snap.trial.session_id === d.id ? snap.trial : null;
    let word;
    let toneName;
    let line;
    if (trial) {
      word = (PHASE_TEXT[lv.phase] || trial.status).toUpperCase();
      toneName = PHASE_TONE[lv.phase] || "live";
      line = `Trial ${trial.slot + 1} of ${d.n_slots} · ${trial.condition_name}${trial.attempt > 1 ? ` · attempt ${trial.attempt}` : ""} · ${trial.status} · source: ${sourceText(trial.subtask_source)}`;
      // The controller's hard depth limit (target + margin) held the drill: say so in words.
      if ((lv.safety_flags || 0) & SAFETY_FLAGS.DEPTH_LIMIT) line += " · DEPTH LIMIT: the drill was stopped at the target + margin";
    } else if (d.status === "running") {
      const next = this.trial(d.next_trial_id);
      const missing = d.missing_slots || [];
      word = next ? "READY" : missing.length ? "SLOTS MISSING" : "ALL DONE";
      toneName = next ? "idle" : missing.length ? "warn" : "ok";
      line = next ? `Next: trial ${next.slot + 1} of ${d.n_slots} · ${next.condition_name}${next.attempt > 1 ? ` · attempt ${next.attempt}` : ""}. Arm it when the participant is ready.`
        : missing.length ? `No valid trial yet for ${slotList(missing)}: redo it, or complete the session anyway.` : "Every slot has a valid trial: complete the session.";
    } else {
      word = d.status.toUpperCase();
      toneName = d.status === "paused" ? "warn" : d.status === "completed" ? "ok" : "idle";
      line = { planned: "Start the session to run its trials.", paused: "Resume the session to go on.", completed: "Every slot has a valid trial.", aborted: "The session was aborted." }[d.status] || "";
    }
    setText(v.phase, word);
    setAttr(v.phase, "data-tone", toneName);
    setText(v.nowLine, line);
    const label = typeof lv.label === "number" ? lv.label : -1;
    setText(v.subtask, trial ? subtaskName(label) : "–");
    setAttr(v.subtask, "data-subtask", trial ? String(label) : null);
    const target = trial ? trial.target_depth_m : lv.target_depth_m;
    const depth = trial && (lv.phase === "contact" || lv.phase === "target" || lv.phase === "retracted") ? Math.max(0, lv.depth_m || 0) : 0;
    const frac = target ? Math.min(1, depth / target) : 0;
    const width = `${(frac * 100).toFixed(1)}%`;
    if (v.fill.style.width !== width) v.fill.style.width = width;
    setText(v.depthText, target ? `${num(depth * 1e3, 1)} of ${num(target * 1e3, 1)} mm` : "–");
    setText(v.timer, trial ? clock(lv.trial_elapsed_s) : "–:––.–");
    if (snap.prompt) this.renderMirror(snap.prompt);
    const noPrompt = snap.prompt_clients === 0;
    v.mirrorWarn.hidden = !noPrompt;
    setText(v.mirrorTitle, noPrompt ? "The prompt page would show" : "Participant sees");
  }

  renderMirror(p) {
    const m = this.view.mirror;
    setAttr(m, "data-screen", p.screen || "waiting");
    setText(m.querySelector(".mirror-title"), p.title || "");
    setText(m.querySelector(".mirror-detail"), p.detail || "");
    const bar = m.querySelector(".mirror-bar");
    const hasProgress = typeof p.progress === "number";
    bar.hidden = !hasProgress;
    if (hasProgress) {
      const width = `${(Math.max(0, Math.min(1, p.progress)) * 100).toFixed(1)}%`;
      const fill = bar.firstElementChild;
      if (fill.style.width !== width) fill.style.width = width;
    }
    setText(m.querySelector(".mirror-trial"), p.trial && p.trial.number ? `Trial ${p.trial.number} of ${p.trial.of}` : "");
  }

  /** The Events panel from the session's stored events (after a reload it is not empty). */
  async loadLog(sessionId) {
    let events;
    try {
      events = await api("GET", `/sessions/${sessionId}/events?limit=10000`, undefined, { what: "Loading the session's events" });
    } catch (err) {
      showError(err);
      return;
    }
    if (!this.view || !this.detail || this.detail.id !== sessionId) return;
    this.view.log.replaceChildren();
    for (const e of events.data.slice(-LOG_LINES)) {
      const tone = e.kind === EVENT_KIND.SAFETY || e.kind === EVENT_KIND.FAULT ? "danger" : "";
      this.addLog(`${e.kind}: ${e.text || ""}`, tone, new Date(e.wall_time));
    }
  }

  addLog(text, toneName = "", at = new Date()) {
    const v = this.view;
    if (!v) return;
    const time = at.toLocaleTimeString();
    v.log.prepend(h("li", { dataset: { tone: toneName } }, h("time", time), " ", text));
    while (v.log.children.length > LOG_LINES) v.log.lastElementChild.remove();
  }

  // ------------------------------------------------------------------ live messages

  onMessage(msg) {
    if (msg.type === MESSAGE.STATE) {
      this.snapshot = msg;
      this.renderNow(msg);
      this.checkDrift(msg.session);
      return;
    }
    if (!this.detail) {
      if (msg.type === MESSAGE.SESSION && msg.session && ["running", "paused"].includes(msg.session.status) && !this.params.length) this.open(msg.session.id);
      return;
    }
    if (msg.type === MESSAGE.TRIAL && msg.trial && msg.trial.session_id === this.detail.id) {
      const t = msg.trial;
      const old = this.trial(t.id);
      if (old && old.status !== t.status) this.addLog(`Trial ${t.slot + 1}${t.attempt > 1 ? `·${t.attempt}` : ""} ${t.condition_name}: ${old.status} → ${t.status}`, t.status === TRIAL_STATUS.FAULTED ? "danger" : "");
      if (old) Object.assign(old, t);
      else this.detail.trials.push(t);
      this.render();
    } else if (msg.type === MESSAGE.SESSION && msg.session && msg.session.id === this.detail.id) {
      if (msg.session.status !== this.detail.status) this.addLog(`Session ${this.detail.status} → ${msg.session.status}`);
      this.mergeSession(msg.session, true);
    } else if (msg.type === MESSAGE.PHASE) {
      const from = typeof msg.previous === "number" ? PHASES[msg.previous] || msg.previous : msg.previous;
      const extra = msg.text && msg.text !== msg.phase ? ` (${msg.text})` : "";
      this.addLog(`Phase ${from ?? "?"} → ${msg.phase}${extra}`, msg.phase === PHASES[PHASE.FAULTED] ? "danger" : "");
    } else if (msg.type === MESSAGE.EVENT && msg.event) {
      const e = msg.event;
      if (e.kind === EVENT_KIND.SAFETY || e.kind === EVENT_KIND.FAULT) this.addLog(`${e.kind === EVENT_KIND.SAFETY ? "Safety" : "Fault"}: ${e.text || e.code}`, "danger");
    } else if (msg.type === MESSAGE.CONTROLLER) {
      this.addLog(`Controller ${msg.state}${msg.reason ? `: ${msg.reason}` : ""}`, msg.state === CONTROLLER_PROCESS.EXITED ? "danger" : "");
    }
  }

  /**
   * The session shown follows the discrete "session" and "trial" messages. A state snapshot can
   * be a moment older than such a message, so it never overwrites them; only when it disagrees
   * for longer than DRIFT_MS (a message was lost) is the session read again.
   */
  checkDrift(active) {
    const d = this.detail;
    if (!d) return;
    let differs = false;
    if (active && active.id === d.id) {
      differs = ["status", "n_completed", "next_trial_id", "active_trial_id"].some((k) => active[k] !== d[k]);
    } else if (d.status === "running" || d.status === "paused") {
      differs = true; // the station says this session is no longer the active one
    }
    if (!differs) {
      this.driftSince = null;
    } else if (!this.driftSince) {
      this.driftSince = performance.now();
    } else if (performance.now() - this.driftSince > DRIFT_MS) {
      this.driftSince = null;
      this.reload();
    }
  }

  mergeSession(pub, rerender) {
    const d = this.detail;
    const keys = ["status", "n_completed", "current_slot", "next_trial_id", "active_trial_id", "ended_at", "started_at", "notes"];
    let changed = false;
    for (const k of keys) {
      if (pub[k] !== undefined && d[k] !== pub[k]) {
        d[k] = pub[k];
        changed = true;
      }
    }
    if (changed || rerender) {
      const known = d.next_trial_id === null || this.trial(d.next_trial_id);
      if (!known) this.reload();
      else this.render();
    }
  }

  async reload() {
    if (!this.detail) return;
    try {
      const fresh = await api("GET", `/sessions/${this.detail.id}`, undefined, { what: "Reloading the session" });
      this.show(fresh);
    } catch (err) {
      showError(err);
    }
  }

  onReconnect() {
    if (this.detail) this.reload();
    else this.start();
  }

  // ------------------------------------------------------------------ actions

  select(id) {
    this.selectedId = id;
    this.render();
  }

  moveSelection(step) {
    const rows = [...this.detail.trials].sort((a, b) => a.slot - b.slot || a.attempt - b.attempt);
    const i = rows.findIndex((t) => t.id === this.selectedId);
    const next = rows[Math.max(0, Math.min(rows.length - 1, (i < 0 ? 0 : i) + step))];
    if (next) {
      this.select(next.id);
      const row = this.view.queue.querySelector(`tr[data-id="${next.id}"]`);
      if (row) row.scrollIntoView({ block: "nearest" });
    }
  }

  armRequest() {
    const d = this.detail;
    const next = this.trial(d.next_trial_id);
    if (!next) {
      toast("info", d.status === "running" ? "No pending trial to arm: redo one, or complete the session." : `The session is ${d.status}: nothing to arm.`);
      return;
    }
    if (this.armPending) {
      this.confirmArm();
      return;
    }
    const v = this.view;
    this.armPending = {
      trialId: next.id,
      timer: setTimeout(() => this.cancelArm("Arming cancelled (no second press)."), ARM_CONFIRM_MS),
    };
    v.confirmLine.dataset.active = "1";
    v.confirmLine.replaceChildren(h("strong", `Arm trial ${next.slot + 1} of ${d.n_slots} (${next.condition_name})?`),
      h("span", h("kbd", "A"), " or ", h("kbd", "Enter"), " arms it · ", h("kbd", "Esc"), " cancels"));
  }

  cancelArm(message) {
    if (!this.armPending) return;
    clearTimeout(this.armPending.timer);
    this.armPending = null;
    const v = this.view;
    delete v.confirmLine.dataset.active;
    v.confirmLine.replaceChildren(message || CONFIRM_HINT);
  }

  confirmArm() {
    const pending = this.armPending;
    this.cancelArm("");
    if (pending && pending.trialId === this.detail.next_trial_id) this.arm();
  }

  async arm() {
    const d = this.detail;
    const next = this.trial(d.next_trial_id);
    if (!next) return;
    if (this.snapshot && this.snapshot.prompt_clients === 0) {
      const answer = await ask({
        title: "No prompt page is open",
        body: "The participant would see no START and no RETRACT. Open /prompt on the participant's screen first, or arm anyway.",
        confirm: "Arm anyway",
        danger: true,
      });
      if (!answer.ok || this.detail.next_trial_id !== next.id) return;
    }
    const body = this.view.source.value ? { source: this.view.source.value } : undefined;
    const what = `Arming trial ${next.slot + 1} (${next.condition_name})`;
    this.arming = next.id;
    const armed = await act(what, () => api("POST", `/trials/${next.id}/arm`, body, { what }), { button: this.view.arm });
    this.arming = null;
    if (!armed) return;
    this.addLog(`Armed trial ${next.slot + 1} ${next.condition_name}`);
    Object.assign(next, armed);
    this.selectedId = armed.id;
    this.render();
  }

  /** The armed or running trial: as the queue knows it, else as the station reports it, else the
   * one being armed right now (an abort pressed just after Arm must find it). */
  activeTrial() {
    const known = this.detail.trials.find((t) => ACTIVE.has(t.status));
    if (known) return known;
    const now = this.snapshot && this.snapshot.trial;
    if (now && now.session_id === this.detail.id && ACTIVE.has(now.status)) return this.trial(now.id) || now;
    return this.arming ? this.trial(this.arming) : undefined;
  }

  async end() {
    const t = this.activeTrial();
    if (!t) {
      toast("info", "No running trial to end.");
      return;
    }
    const answer = await ask({
      title: `End trial ${t.slot + 1} now?`,
      body: "It is stored as completed at this moment, even if the target depth was not reached.",
      confirm: "End trial",
    });
    if (!answer.ok) return;
    const what = `Ending trial ${t.slot + 1}`;
    const ended = await act(what, () => api("POST", `/trials/${t.id}/end`, undefined, { what }), { button: this.view.end });
    if (ended) this.mergeTrial(ended);
  }

  async abort() {
    const t = this.activeTrial();
    if (!t) {
      toast("info", "No armed or running trial to abort.");
      return;
    }
    const answer = await ask({
      title: `Abort trial ${t.slot + 1} (${t.condition_name})?`,
      body: "The robot stops the trial; the attempt is kept as aborted and can be redone.",
      confirm: "Abort trial",
      danger: true,
      input: { label: "Reason", value: "operator", required: true },
    });
    if (!answer.ok) return;
    const what = `Aborting trial ${t.slot + 1}`;
    const aborted = await act(what, () => api("POST", `/trials/${t.id}/abort`, { reason: answer.value }, { what }), { button: this.view.abort });
    if (aborted) this.mergeTrial(aborted);
  }

  async redo() {
    const t = this.trial(this.selectedId);
    if (!t) return;
    const answer = await ask({
      title: `Redo trial ${t.slot + 1} (${t.condition_name})?`,
      body: t.invalid ? "A new attempt of this slot is queued; this attempt is kept." : "A new attempt of this slot is queued; this attempt is kept and marked invalid.",
      confirm: "Redo",
      input: { label: "Reason (optional)", value: "", required: false },
    });
    if (!answer.ok) return;
    const what = `Redoing trial ${t.slot + 1}`;
    const body = answer.value ? { reason: answer.value } : {};
    const created = await act(what, () => api("POST", `/trials/${t.id}/redo`, body, { what }), { button: this.view.redo });
    if (!created) return;
    this.addLog(`Redo of trial ${t.slot + 1}: attempt ${created.attempt} queued`);
    toast("ok", `Trial ${t.slot + 1}: attempt ${created.attempt} queued.`);
    await this.reload();
  }

  async invalidate() {
    const t = this.trial(this.selectedId);
    if (!t || t.invalid) return;
    const answer = await ask({
      title: `Mark trial ${t.slot + 1} (${t.condition_name}) invalid?`,
      body: "Its data is kept but not counted; a new attempt of its slot is queued (the protocol says where: next, or at the end).",
      confirm: "Mark invalid",
      danger: true,
      input: { label: "Reason", value: "", required: true, placeholder: "e.g. participant let go" },
    });
    if (!answer.ok) return;
    const what = `Marking trial ${t.slot + 1} invalid`;
    const marked = await act(what, () => api("POST", `/trials/${t.id}/invalidate`, { reason: answer.value }, { what }), { button: this.view.invalid });
    if (marked) {
      this.mergeTrial(marked);
      this.reload();
    }
  }

  async saveNote() {
    const t = this.trial(this.selectedId);
    if (!t) return;
    const notes = this.view.note.value.trim();
    const what = `Saving the note on trial ${t.slot + 1}`;
    const saved = await act(what, () => api("PATCH", `/trials/${t.id}`, { notes: notes || null }, { what }), { button: this.view.saveNote, done: `Note saved on trial ${t.slot + 1}.` });
    if (saved) {
      this.view.note.dataset.trial = "";
      this.mergeTrial(saved);
    }
  }

  openReview(id = this.selectedId) {
    const t = this.trial(id);
    if (t && t.n_samples > 0) go(`#/review/${t.id}`);
    else if (t) toast("info", `Trial ${t.slot + 1} has no recorded samples yet.`);
  }

  mergeTrial(t) {
    const old = this.trial(t.id);
    if (old) Object.assign(old, t);
    else this.detail.trials.push(t);
    this.render();
  }

  async sessionAction(action) {
    const d = this.detail;
    let body;
    if (action === "complete") {
      const missing = d.missing_slots || [];
      const left = missing.length;
      const answer = await ask({
        title: `Complete session ${d.id}?`,
        body: left ? `No valid trial yet for ${slotList(missing)}; completing ends the session anyway.` : "Every slot has a valid trial.",
        confirm: "Complete session",
        danger: left > 0,
      });
      if (!answer.ok) return;
    } else if (action === "abort") {
      const answer = await ask({
        title: `Abort session ${d.id} (${d.participant_code})?`,
        body: "The session ends as aborted; its recorded trials are kept.",
        confirm: "Abort session",
        danger: true,
        input: { label: "Reason", value: "operator", required: true },
      });
      if (!answer.ok) return;
      body = { reason: answer.value };
    }
    const what = `${action[0].toUpperCase()}${action.slice(1)} session ${d.id}`;
    const fresh = await act(what, () => api("POST", `/sessions/${d.id}/${action}`, body, { what }));
    if (fresh) {
      this.addLog(`Session ${fresh.status}`);
      this.show(fresh);
    }
  }

  onKey(event) {
    if (!this.detail) return false;
    const key = event.key;
    if (key === "Escape") {
      if (this.armPending) this.cancelArm("Arming cancelled.");
      return true;
    }
    if (key === "Enter" && this.armPending) {
      this.confirmArm();
      return true;
    }
    switch (key.toLowerCase()) {
      case "a":
        this.armRequest();
        return true;
      case "e":
        this.end();
        return true;
      case "x":
        this.abort();
        return true;
      case "d":
        if (!this.view.redo.disabled) this.redo();
        return true;
      case "i":
        if (!this.view.invalid.disabled) this.invalidate();
        return true;
      case "n":
        if (!this.view.note.disabled) this.view.note.focus();
        return true;
      case "o":
        this.openReview();
        return true;
      case "arrowdown":
      case "j":
        this.moveSelection(1);
        return true;
      case "arrowup":
      case "k":
        this.moveSelection(-1);
        return true;
      default:
        return false;
    }
  }

  unmount() {
    this.cancelArm("");
  }
}

export function badge(status) {
  const tone = {
    pending: "idle", armed: "warn", running: "live", completed: "ok", aborted: "muted", faulted: "danger",
    planned: "idle", paused: "warn",
  }[status] || "idle";
  return h("span.badge", { dataset: { tone } }, status);
}
