// Results page: a protocol's study analysis, the same as `phrilab analyze` on the station's
// database (GET /api/protocols/{id}/results): progress across participants and the order
// policy's balance, per-condition means with 95 % CIs, the RM-ANOVA and pairwise tests, the
// figures, and the report as a download. The server computes it in the background and keeps it
// until the data change; the page follows sessions and trials as they finish and shows when
// the numbers were computed, and a "computing…" state while newer ones are on their way.

import { act, api, dateTime, go, h, setText, showError, toast } from "./console-core.js";
import { FINISHED_TRIAL, MESSAGE, RESULTS_STATE } from "./generated/wire.js";

const POLL_MS = 1500; // while computing or waiting
const SETTLE_MS = 400; // a burst of session and trial messages makes one request

const STATE_VIEW = {
  [RESULTS_STATE.READY]: ["ok", "Up to date"],
  [RESULTS_STATE.COMPUTING]: ["live", "Computing…"],
  [RESULTS_STATE.WAITING]: ["warn", "Waiting"],
  [RESULTS_STATE.FAILED]: ["danger", "Failed"],
  [RESULTS_STATE.EMPTY]: ["muted", "No sessions"],
};

/** x with 4 significant digits, as the report writes it ("–" when there is none). */
export function sig(x, digits = 4) {
  if (typeof x !== "number" || !Number.isFinite(x)) return "–";
  return String(Number(x.toPrecision(digits)));
}

/** A p value as the report writes it. */
export function pValue(p) {
  if (typeof p !== "number" || !Number.isFinite(p)) return "–";
  return p < 1e-12 ? "< 1e-12" : String(Number(p.toPrecision(3)));
}

/** A relative change as a signed percentage. */
export function percent(x) {
  if (typeof x !== "number" || !Number.isFinite(x)) return "–";
  const text = (x * 100).toFixed(1);
  return `${x > 0 && Number(text) !== 0 ? "+" : ""}${text.replace(/^-0\.0$/, "0.0")} %`;
}

/** hh:mm:ss, local time (the day is in the button's title). */
function clockTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  return [d.getHours(), d.getMinutes(), d.getSeconds()].map((n) => String(n).padStart(2, "0")).join(":");
}

function filename(disposition, fallback) {
  const match = disposition ? /filename\*?=(?:UTF-8'')?"?([^";]+)"?/i.exec(disposition) : null;
  return match ? decodeURIComponent(match[1]) : fallback;
}

/** Hand a fetched response to the browser as a download; resolves to the file name. */
async function saveResponse(response, fallback) {
  const name = filename(response.headers.get("content-disposition"), fallback);
  const blob = await response.blob();
  const url = URL.createObjectURL(blob);
  const a = h("a", { href: url, download: name, hidden: true });
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
  return name;
}

export function mount(root, params) {
  const page = new ResultsPage(root);
  page.start(params[0] ? Number(params[0]) : null);
  return page;
}

class ResultsPage {
  constructor(root) {
    this.root = root;
    this.protocolId = null;
    this.results = null;
    this.shownRevision = null; // the analysis whose figures are on the page
    this.sessionIds = new Set();
    this.figureUrls = [];
    this.timer = null;
    this.loading = false;
    this.again = false;
    this.gone = false;

    this.picker = h("select", { id: "rs-protocol", "aria-label": "Protocol" });
    this.picker.addEventListener("change", () => go(`#/results/${this.picker.value}`));
    this.badge = h("span.badge", { id: "rs-state" }, "…");
    this.status = h("span.status-line", { id: "rs-status" }, "Loading…");
    this.progress = h("progress", { id: "rs-progress", max: 1, hidden: true });
    this.download = h("button.primary", { type: "button", id: "rs-download", disabled: true }, "Download report");
    this.download.addEventListener("click", () => this.downloadReport());
    const reload = h("button", { type: "button", id: "rs-reload" }, "Reload");
    reload.addEventListener("click", () => this.load());
    this.staleLine = h("p.stale-line", { id: "rs-stale", hidden: true });
    this.body = h("div.results", { id: "rs-body" });
    this.el = h("div.results-page", { id: "rs-page" },
      h("div.page-head.results-head", h("h1", "Results"), this.picker,
        h("div.results-state", this.badge, this.status, this.progress), this.download, reload),
      this.staleLine, this.body);
    root.append(this.el);
  }

  async start(protocolId) {
    let protocols;
    try {
      protocols = (await api("GET", "/protocols?limit=1000", undefined, { what: "Loading protocols" })).data;
    } catch (err) {
      showError(err);
      this.body.replaceChildren(h("p.form-error", err.message));
      return;
    }
    if (this.gone) return;
    if (!protocols.length) {
      this.setState(RESULTS_STATE.EMPTY, "no protocols yet");
      this.body.replaceChildren(h("div.empty-state", { id: "rs-empty" }, h("h2", "No protocols yet"),
        h("p.muted", "Create one on the Protocols page, run sessions, and their results appear here.")));
      return;
    }
    if (protocolId === null) {
      // The newest protocol a session uses (locked), else the newest one.
      const used = protocols.filter((p) => p.locked);
      go(`#/results/${(used.length ? used : protocols).at(-1).id}`);
      return;
    }
    this.protocolId = protocolId;
    this.picker.replaceChildren(...protocols.map((p) => h("option", { value: p.id, selected: p.id === protocolId },
      `${p.name}${p.locked ? "" : " (no sessions)"}`)));
    if (!protocols.some((p) => p.id === protocolId)) {
      this.picker.prepend(h("option", { value: protocolId, selected: true }, `protocol ${protocolId}`));
    }
    this.load();
  }

  /** Read the Results now; while they compute (or wait), read again shortly. */
  async load() {
    if (this.protocolId === null || this.gone) return;
    if (this.loading) {
      this.again = true;
      return;
    }
    clearTimeout(this.timer);
    this.timer = null;
    this.loading = true;
    let results = null;
    try {
      results = await api("GET", `/protocols/${this.protocolId}/results`, undefined, { what: "Loading the results" });
    } catch (err) {
      if (!this.gone) {
        this.setState(RESULTS_STATE.FAILED, err.message);
        if (err.status !== 404) showError(err);
        else this.body.replaceChildren(h("p.form-error", err.message));
      }
    } finally {
      this.loading = false;
    }
    if (this.gone) return;
    if (results) {
      this.results = results;
      this.render(results);
    }
    const pending = results && (results.state === RESULTS_STATE.COMPUTING || results.state === RESULTS_STATE.WAITING);
    if (this.again) {
      this.again = false;
      this.load();
    } else if (pending) {
      this.timer = setTimeout(() => this.load(), POLL_MS);
    }
  }

  soon() {
    if (this.gone || this.loading) {
      this.again = true;
      return;
    }
    clearTimeout(this.timer);
    this.timer = setTimeout(() => this.load(), SETTLE_MS);
  }

  setState(state, text) {
    const [tone, word] = STATE_VIEW[state] || ["muted", state];
    this.badge.dataset.tone = tone;
    setText(this.badge, word);
    setText(this.status, text);
    this.el.dataset.state = state;
  }

  render(r) {
    const a = r.analysis;
    const c = r.computing;
    let text = r.detail;
    if (r.state === RESULTS_STATE.READY && a) {
      text = `Computed ${clockTime(r.computed_at)} in ${sig(r.compute_s, 2)} s · ${a.sessions.length} session${a.sessions.length === 1 ? "" : "s"}, ${a.n_attempts} attempts`;
    } else if (c) {
      text = !c.total ? "reading the trials" : c.done < c.total ? `${c.done} of ${c.total} trials evaluated` : `${c.total} trials evaluated, drawing the figures`;
    }
    this.setState(r.state, text);
    this.staleLine.hidden = !(a && r.stale);
    if (a && r.stale) {
      setText(this.staleLine, `Shown below: the results computed ${clockTime(r.computed_at)}, before the latest changes to the data.`);
    }
    this.el.dataset.revision = r.computed_revision || "";
    this.el.dataset.stale = r.stale ? "1" : "0";
    this.progress.hidden = !c;
    if (c && c.total) this.progress.value = c.done / c.total;
    else this.progress.removeAttribute("value");
    this.download.disabled = !a;
    this.download.title = a ? `report.html of the results computed ${dateTime(r.computed_at)}` : "not computed yet";
    if (!a) {
      this.sessionIds = new Set();
      this.clearFigures();
      this.shownRevision = null;
      const words = r.state === RESULTS_STATE.EMPTY
        ? h("div.empty-state", { id: "rs-empty" }, h("h2", "No session of this protocol yet"),
          h("p.muted", "Results appear here as sessions of the protocol are recorded."))
        : r.state === RESULTS_STATE.FAILED
          ? h("p.form-error", { id: "rs-error" }, r.error || r.detail)
          : h("div.empty-state", h("h2", "Computing the results…"),
            h("p.muted", "The server analyses the protocol's trials (the same analysis as phrilab analyze); it takes a few seconds per dozen trials."));
      this.body.replaceChildren(words);
      return;
    }
    if (r.computed_revision === this.shownRevision) return; // the same analysis: nothing moves
    this.shownRevision = r.computed_revision;
    this.sessionIds = new Set(a.sessions.map((s) => s.session));
    this.body.replaceChildren(...[
      r.error ? h("p.form-error", { id: "rs-error" }, `The newest analysis failed: ${r.error}`) : null,
      a.notes.length ? h("div.note", { id: "rs-notes" }, h("strong", "Notes"), h("ul", a.notes.map((n) => h("li", n)))) : null,
      h("div.results-row", this.progressCard(a), this.balanceCard(a)),
      this.summaryCard(a),
      this.anovaCard(a),
      this.figuresCard(a),
      this.excludedCard(a)].filter(Boolean));
  }

  // ------------------------------------------------------------------ sections

  progressCard(a) {
    const slots = a.sessions.reduce((n, s) => n + s.slots, 0);
    const valid = a.sessions.reduce((n, s) => n + s.valid_slots, 0);
    return h("section.card", h("h2", "Progress"),
      h("p", { id: "rs-progress-line" }, `${a.n_sessions_completed} of ${a.sessions.length} sessions completed · ${valid} of ${slots} slots valid · ${a.n_valid} of ${a.n_attempts} attempts count`),
      h("table.table.compact", { id: "rs-sessions" },
        h("thead", h("tr", h("th.num", "Session"), h("th", "Participant"), h("th", "Status"), h("th.num", "Valid slots"), h("th.num", "Attempts"))),
        h("tbody", a.sessions.map((s) => h("tr", { dataset: { session: s.session } },
          h("td.num", s.session), h("td.code", s.participant),
          h("td", h("span.badge", { dataset: { tone: s.status === "completed" ? "ok" : s.status === "aborted" ? "danger" : "live" } }, s.status || "–")),
          h("td.num", `${s.valid_slots} / ${s.slots}`), h("td.num", s.attempts))))));
  }

  balanceCard(a) {
    const slots = Object.keys(a.order_balance).sort((x, y) => Number(x) - Number(y));
    const counts = slots.map((slot) => a.conditions.map((c) => a.order_balance[slot][c] || 0));
    const flat = counts.flat();
    const even = flat.length > 0 && flat.every((n) => n === flat[0]);
    return h("section.card", h("h2", "Order balance"),
      h("p.muted.small", `${a.order_policy} order${a.seed !== null ? `, seed ${a.seed}` : ""}: how many sessions ran each condition in each slot. ${even ? "Balanced: every condition equally often in every slot." : "Not balanced: some conditions run more often than others in a slot."}`),
      h("div.scroll.short", h("table.table.compact", { id: "rs-balance" },
        h("thead", h("tr", h("th", "Slot"), a.conditions.map((c) => h("th.num", c)))),
        h("tbody", slots.map((slot, i) => h("tr", h("th", slot), counts[i].map((n) => h("td.num", { class: n ? "" : "zero" }, n))))))));
  }

  summaryCard(a) {
    const paper = a.metrics.filter((m) => m.paper);
    const cell = (c, key) => a.condition_summary.find((s) => s.condition === c && s.metric === key);
    const meanCi = (s, m) => {
      if (!s || s.mean === null) return "–";
      const k = m.display_scale;
      return s.ci_low === null ? sig(s.mean * k) : `${sig(s.mean * k)} [${sig(s.ci_low * k)}, ${sig(s.ci_high * k)}]`;
    };
    const doc = a.document.conditions;
    const table = (metrics, id) => h("table.table.results-table", { id },
      h("thead", h("tr", h("th", "Condition"), h("th.num", "Partic."), h("th.num", "Trials"), h("th.num", "Excl."),
        metrics.map((m) => h("th.num", { title: m.meaning }, `${m.label} (${m.display_unit})`, h("div.small.muted", `vs ${a.reference}`))))),
      h("tbody", a.conditions.map((c) => h("tr", { dataset: { condition: c } },
        h("th", c), h("td.num", doc[c].n_participants), h("td.num", doc[c].n_trials), h("td.num", doc[c].excluded.length),
        metrics.map((m) => {
          const s = cell(c, m.key);
          return h("td.num", { dataset: { metric: m.key, mean: s && s.mean !== null ? s.mean : "" } },
            h("span.mean-ci", meanCi(s, m)),
            h("div.change", c === a.reference ? "reference" : percent(s ? s.relative_change_vs_reference : null)));
        })))));
    const others = a.metrics.filter((m) => !m.paper);
    return h("section.card", h("h2", "Per condition: population mean [95 % CI]"),
      h("p.muted.small", `The mean over participants of each participant's mean over valid trials, its 95 % t interval, and the change against ${a.reference}. Velocities in mm/s.`),
      h("div.table-scroll", table(paper, "rs-summary")),
      others.length ? h("details", h("summary", "Every other metric"), h("div.table-scroll", table(others, "rs-summary-more"))) : null);
  }

  anovaCard(a) {
    const label = Object.fromEntries(a.metrics.map((m) => [m.key, m.label]));
    const order = a.metrics.map((m) => m.key);
    const anova = [...a.anova].sort((x, y) => order.indexOf(x.metric) - order.indexOf(y.metric));
    const pairs = [...a.pairwise].sort((x, y) => order.indexOf(x.metric) - order.indexOf(y.metric));
    const who = a.anova_participants.length
      ? `${a.anova_participants.length} participants with a valid trial in every condition`
      : "fewer than two participants have a valid trial in every condition: no ANOVA yet";
    return h("section.card", h("h2", "Repeated-measures ANOVA"),
      h("p.muted.small", `One-way, condition as the factor, over ${who}. Greenhouse–Geisser and Huynh–Feldt corrected p beside the uncorrected one.`),
      anova.length ? h("div.table-scroll", h("table.table.results-table", { id: "rs-anova" },
        h("thead", h("tr", h("th", "Metric"), h("th.num", "n"), h("th.num", "F"), h("th.num", "df"), h("th.num", "p"),
          h("th.num", "ε GG"), h("th.num", "p GG"), h("th.num", "ε HF"), h("th.num", "p HF"), h("th.num", "η²p"))),
        h("tbody", anova.map((r) => h("tr", { dataset: { metric: r.metric } },
          h("th", label[r.metric] || r.metric), h("td.num", r.n_participants), h("td.num", { dataset: { f: r.f ?? "" } }, sig(r.f)),
          h("td.num", `${sig(r.df1, 3)}, ${sig(r.df2, 3)}`), h("td.num", pValue(r.p)),
          h("td.num", sig(r.eps_gg, 3)), h("td.num", pValue(r.p_gg)), h("td.num", sig(r.eps_hf, 3)), h("td.num", pValue(r.p_hf)),
          h("td.num", sig(r.partial_eta_squared, 3)))))))
        : h("p.muted", { id: "rs-anova-none" }, "No ANOVA yet (see the notes)."),
      pairs.length ? h("details", { open: true }, h("summary", `Pairwise paired t-tests (Bonferroni), significant below p = ${a.significance_p}`),
        h("div.table-scroll", h("table.table.results-table", { id: "rs-pairwise" },
          h("thead", h("tr", h("th", "Metric"), h("th", "Pair"), h("th.num", "t"), h("th.num", "df"), h("th.num", "p (Bonf.)"), h("th.num", "d_z"), h("th", ""))),
          h("tbody", pairs.map((p) => h("tr", { dataset: { metric: p.metric, pair: `${p.a}-${p.b}` } },
            h("th", label[p.metric] || p.metric), h("td", `${p.a} – ${p.b}`), h("td.num", sig(p.t)), h("td.num", p.df),
            h("td.num", pValue(p.p_bonferroni)), h("td.num", sig(p.dz, 3)),
            h("td", p.significant ? h("span.badge", { dataset: { tone: "ok" } }, `p < ${a.significance_p}`) : ""))))))) : null);
  }

  figuresCard(a) {
    this.clearFigures();
    const grid = h("div.figures", { id: "rs-figures" }, a.figures.map((f) => {
      const img = h("img", { alt: f.title, dataset: { name: f.name } });
      this.loadFigure(img, f);
      const save = (url, ext) => h("button.link", { type: "button", onclick: () => this.saveFigure(url, `${f.name}.${ext}`) }, ext.toUpperCase());
      return h("figure.card.figure", { dataset: { name: f.name } },
        h("div.figure-title", h("strong", f.title), h("span.figure-links", save(f.png_url, "png"), save(f.svg_url, "svg"))),
        h("div.figure-box", img),
        h("figcaption.muted.small", f.caption));
    }));
    return h("section", h("h2.section-title", "Figures"),
      a.figures.length ? grid : h("p.muted", "No figures: no valid trial yet."));
  }

  excludedCard(a) {
    return h("section.card", h("h2", `Excluded attempts (${a.excluded.length})`),
      a.excluded.length ? h("div.scroll.short", h("table.table.compact", { id: "rs-excluded" },
        h("thead", h("tr", h("th", "Participant"), h("th.num", "Session"), h("th", "Condition"), h("th.num", "Slot"), h("th.num", "Attempt"), h("th", "Why"))),
        h("tbody", a.excluded.map((e) => h("tr", h("td.code", e.participant), h("td.num", e.session), h("td", e.condition),
          h("td.num", e.slot), h("td.num", e.attempt), h("td", e.reason || "–"))))))
        : h("p.muted", "None: every attempt that ran counts."));
  }

  // ------------------------------------------------------------------ figures and downloads

  async loadFigure(img, f) {
    // The figures need the operator token: fetched here and shown from an object URL.
    try {
      const response = await api("GET", f.png_url.replace(/^\/api/, ""), undefined, { what: `Figure ${f.title}`, raw: true });
      const url = URL.createObjectURL(await response.blob());
      if (this.gone || !img.isConnected) {
        URL.revokeObjectURL(url);
        return;
      }
      this.figureUrls.push(url);
      img.addEventListener("load", () => { img.dataset.loaded = "1"; }, { once: true });
      img.src = url;
    } catch (err) {
      img.replaceWith(h("p.form-error", err.message));
    }
  }

  clearFigures() {
    for (const url of this.figureUrls) URL.revokeObjectURL(url);
    this.figureUrls = [];
  }

  async saveFigure(url, fallback) {
    const what = `Saving ${fallback}`;
    const name = await act(what, async () => saveResponse(await api("GET", url.replace(/^\/api/, ""), undefined, { what, raw: true }), fallback));
    if (name) toast("ok", `Saved ${name}.`);
  }

  async downloadReport() {
    const what = "Downloading the report";
    const name = await act(what, async () => saveResponse(
      await api("GET", `/protocols/${this.protocolId}/results/report`, undefined, { what, raw: true }),
      `phrilab-results-${this.protocolId}.html`), { button: this.download });
    if (name) {
      this.el.dataset.downloaded = name;
      toast("ok", `Report saved: ${name}.`);
    }
  }

  // ------------------------------------------------------------------ console hooks

  onMessage(msg) {
    if (msg.type === MESSAGE.SESSION && msg.session && msg.session.protocol_id === this.protocolId) this.soon();
    // A new session of the protocol comes as a session message first.
    if (msg.type === MESSAGE.TRIAL && msg.trial && FINISHED_TRIAL.includes(msg.trial.status)
      && this.sessionIds.has(msg.trial.session_id)) this.soon();
  }

  onReconnect() {
    this.load();
  }

  unmount() {
    this.gone = true;
    clearTimeout(this.timer);
    this.clearFigures();
  }
}
