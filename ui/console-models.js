// Models page: the trained subtask classifiers in the registry, their validation metrics, which
// one is active (new trials use it), activating another or none, and adding a model file.
// Without a model registry on the server (GET /api/models answers 404) the page says so.

import { act, api, ask, bytes, dateTime, h, num, showError, toast } from "./console-core.js";

const SHOWN_METRICS = [
  ["accuracy", "accuracy"],
  ["f1_weighted", "weighted F1"],
  ["weighted_f1", "weighted F1"],
];

/** "accuracy 97.1 % · weighted F1 96.8 %", from the top level or one level down (raw, ...). */
export function metricsText(metrics) {
  if (!metrics || typeof metrics !== "object") return "";
  const parts = [];
  const take = (obj, prefix) => {
    const seen = new Set();
    for (const [key, label] of SHOWN_METRICS) {
      const v = obj[key];
      if (typeof v === "number" && !seen.has(label)) {
        seen.add(label);
        parts.push(`${prefix}${label} ${v <= 1 ? `${num(v * 100, 1)} %` : num(v, 2)}`);
      }
    }
  };
  take(metrics, "");
  if (!parts.length) {
    for (const [key, value] of Object.entries(metrics)) {
      if (value && typeof value === "object" && !Array.isArray(value)) take(value, `${key} `);
      if (parts.length >= 4) break;
    }
  }
  return parts.join(" · ");
}

// The model gate's evaluation on held-out recordings, in one line.
function gateText(m) {
  const e = m.evaluation;
  if (!e) return "Gate: not evaluated yet (activating evaluates it)";
  if (e.problem) return `Gate: not evaluated (${e.problem})${m.activation_reason ? ` · activated anyway: ${m.activation_reason}` : ""}`;
  const classes = Object.entries(e.per_class).map(([k, v]) => `${k} ${num(v * 100, 0)}%`).join(", ");
  const delay = ["driving", "contact"].map((k) => `${k} ${e.delay_ms[k].median === null ? "missed" : `${num(e.delay_ms[k].median, 0)} ms`}`).join(", ");
  return `Gate ${e.passed ? "passed" : "BELOW FLOOR"} (${num(e.floor * 100, 0)}%): ${classes}; delay ${delay}; ${e.false_transitions} false transitions on ${e.n_trials} held-out trials${m.activation_reason ? ` · activated anyway: ${m.activation_reason}` : ""}`;
}

export function mount(root) {
  const body = h("div", { id: "models-body" }, h("p.muted", "Loading…"));
  const reload = h("button", { type: "button", id: "models-reload" }, "Reload");
  const file = h("input", { type: "file", id: "models-file", accept: ".phm,application/octet-stream", hidden: true });
  const upload = h("button", { type: "button", id: "models-upload" }, "Add model file…");
  const none = h("button", { type: "button", id: "models-deactivate" }, "Use no model");
  root.append(
    h("div.page-head", h("h1", "Models"), h("p.muted", "Subtask classifiers: which one new trials use, and how well each did on validation data."),
      none, upload, file, reload),
    h("section.card", body));
  upload.addEventListener("click", () => file.click());
  file.addEventListener("change", async () => {
    const chosen = file.files && file.files[0];
    file.value = "";
    if (!chosen) return;
    const what = `Adding model ${chosen.name}`;
    const added = await act(what, async () => {
      const response = await api("POST", `/models?name=${encodeURIComponent(chosen.name.replace(/\.phm$/, ""))}`, undefined, {
        what, raw: true, body: chosen, contentType: "application/octet-stream",
      });
      return response.json();
    }, { button: upload });
    if (added) {
      toast("ok", `Model ${added.name} added (not active yet).`);
      load();
    }
  });
  none.addEventListener("click", async () => {
    const answer = await ask({
      title: "Use no classifier model?",
      body: "Trials armed from now on use the subtask source chosen when arming (the simulation's truth, or rules).",
      confirm: "Use no model",
    });
    if (!answer.ok) return;
    const what = "Deactivating the model";
    if (await act(what, () => api("POST", "/models/deactivate", undefined, { what }), { button: none, done: "No model is active now." }) !== undefined) load();
  });

  async function load() {
    let list;
    try {
      list = await api("GET", "/models", undefined, { what: "Loading the model registry" });
    } catch (err) {
      if (err.status === 404) {
        body.replaceChildren(h("div.empty-state", { id: "models-missing" },
          h("h2", "No model registry yet"),
          h("p", "This server has no model registry (GET /api/models answered: ", h("code", err.detail), ")."),
          h("p.muted", "Trials run with the subtask source chosen when arming (the simulation's truth, or rules). Once the registry is installed, trained models appear here and one can be made active.")));
        return;
      }
      body.replaceChildren(h("p.form-error", err.message));
      showError(err);
      return;
    }
    const models = Array.isArray(list) ? list : list.data || [];
    none.disabled = !models.some((m) => m.active);
    if (!models.length) {
      body.replaceChildren(h("div.empty-state", { id: "models-empty" }, h("h2", "No trained models yet"),
        h("p.muted", "Train one (phrilab train), then add its file here (Add model file…).")));
      return;
    }
    const rows = models.map((m) => {
      const metrics = m.metrics || {};
      const summary = metricsText(metrics);
      const activate = h("button", { type: "button", dataset: { id: m.id }, disabled: Boolean(m.active) }, m.active ? "Active" : "Activate…");
      activate.addEventListener("click", async () => {
        const answer = await ask({
          title: `Activate model ${m.name}?`,
          body: "Trials armed from now on use it; trials already recorded keep the model they ran with.",
          confirm: "Activate",
        });
        if (!answer.ok) return;
        const what = `Activating model ${m.name}`;
        let done;
        try {
          done = await api("POST", `/models/${m.id}/activate`, undefined, { what });
        } catch (err) {
          if (err.status !== 409) {
            showError(err);
            return;
          }
          // Below the gate's floor (or nothing held out to evaluate on): only with a reason.
          const again = await ask({
            title: `Model ${m.name} is below the gate`,
            body: `${err.detail}`,
            confirm: "Activate anyway",
            danger: true,
            input: { label: "Reason (recorded with the model)", value: "", required: true },
          });
          if (!again.ok) {
            load();
            return;
          }
          done = await act(what, () => api("POST", `/models/${m.id}/activate`, { reason: again.value }, { what }), { button: activate });
          if (done === undefined) return;
        }
        toast("ok", `Model ${m.name} is now active.`);
        load();
      });
      return h("tr", { class: m.active ? "selected" : "", dataset: { id: m.id } },
        h("td", h("strong", m.name || `model ${m.id}`), m.notes ? h("div.muted.small", m.notes) : null),
        h("td", m.active ? h("span.badge", { dataset: { tone: "ok" } }, "active") : ""),
        h("td", summary || h("span.muted", "no metrics"), h("div.small.gate", { dataset: { id: m.id } }, gateText(m))),
        h("td.code", m.sha256 ? m.sha256.slice(0, 12) : "–"),
        h("td.num", bytes(m.n_bytes)),
        h("td", dateTime(m.created_at)),
        h("td", activate),
        h("td", h("details", h("summary", "all metrics"), h("pre.small", JSON.stringify(metrics, null, 1)))));
    });
    body.replaceChildren(h("table.table", { id: "models-table" },
      h("thead", h("tr", h("th", "Model"), h("th", ""), h("th", "Validation"), h("th", "SHA-256"), h("th", "Size"), h("th", "Created"), h("th", ""), h("th", ""))),
      h("tbody", rows)));
  }

  reload.addEventListener("click", load);
  load();
  return { onReconnect: load };
}
