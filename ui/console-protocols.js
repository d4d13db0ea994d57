// Protocols page: a study design from the condition library (each condition's parameters
// shown), repetitions, order policy and seed, target depth; a preview of the generated order.
// A protocol is locked once a session uses it: then only its name and description change.

import { act, api, dateTime, h, num, setText, showError, toast } from "./console-core.js";
import { SUBTASKS } from "./generated/wire.js";

const POLICIES = {
  shared: "Shared: one seeded shuffle, the same for every participant (the paper)",
  "per-participant": "Per participant: shuffled, seeded by the seed and the participant code",
  blocked: "Blocked: each repetition a block of every condition once, shuffled per participant",
  "latin-square": "Latin square: balanced (Williams) rows, by completed participants",
};
const NEEDS_CODE = new Set(["per-participant", "blocked"]);

/** A condition parameter: a number, {idle, driving, contact}, or [at start, at contact]. */
export function param(v, digits = 0) {
  if (typeof v === "number") return num(v, v % 1 ? 2 : digits);
  if (Array.isArray(v)) return v.map((x) => num(x, x % 1 ? 2 : digits)).join(" → ");
  if (v && typeof v === "object") {
    const values = SUBTASKS.map((k) => v[k]);
    if (values.every((x) => x === values[0])) return num(values[0], values[0] % 1 ? 2 : digits);
    return values.map((x) => num(x, x % 1 ? 2 : digits)).join(" / ");
  }
  return "–";
}

export function mount(root) {
  const list = h("tbody");
  const tableBody = h("tbody");
  const name = h("input", { id: "pr-name", required: true, maxLength: 128, placeholder: "e.g. testing study" });
  const description = h("textarea", { id: "pr-description", rows: 2, maxLength: 10000 });
  const reps = h("input", { id: "pr-reps", type: "number", min: 1, max: 100, step: 1, value: "4" });
  const policy = h("select", { id: "pr-policy" }, Object.entries(POLICIES).map(([v, text]) => h("option", { value: v }, text)));
  const seed = h("input", { id: "pr-seed", type: "number", min: 0, max: Number.MAX_SAFE_INTEGER, step: 1, placeholder: "drawn by the server" });
  const depth = h("input", { id: "pr-depth", type: "number", min: 0.5, max: 50, step: 0.1, value: "5.0" });
  const requeue = h("select", { id: "pr-requeue", title: "Where a slot without a valid attempt (aborted, faulted, ended early, marked invalid) runs again" },
    h("option", { value: "next" }, "Re-run a failed slot next (default)"),
    h("option", { value: "end" }, "Re-run failed slots at the end"));
  const randomSeed = h("button", { type: "button", title: "A random seed now" }, "Random");
  const chosen = h("p.chosen.muted", { id: "pr-chosen" });
  const lockNote = h("p.note", { hidden: true }, "Locked: a session uses this protocol, so its design cannot change. Create a new protocol for another design.");
  const save = h("button.primary", { type: "submit", id: "pr-save" }, "Create protocol");
  const newButton = h("button", { type: "button", id: "pr-new" }, "New protocol");
  const error = h("p.form-error", { role: "alert" });
  const title = h("h2", "New protocol");
  const previewCode = h("input", { id: "pr-preview-code", maxLength: 32, placeholder: "participant code (optional)" });
  const previewButton = h("button", { type: "button", id: "pr-preview" }, "Preview order");
  const previewOut = h("div.preview", { id: "pr-preview-out" }, h("p.muted", "Save the protocol, then preview the order a session would get."));

  let library = [];
  let protocols = [];
  let editing = null;
  let selection = [];

  const form = h("form.card.editor.wide", { id: "protocol-form", novalidate: true },
    title, lockNote,
    h("div.row",
      h("label.field.grow", h("span", "Name"), name),
      h("label.field", h("span", "Repetitions"), reps),
      h("label.field", h("span", "Target depth (mm)"), depth)),
    h("label.field", h("span", "Description"), description),
    h("div.field", h("span", "Conditions (tick to include; the order of ticking is the protocol's order)"),
      h("div.scroll.short", h("table.table.conditions", { id: "conditions-table" },
        h("thead", h("tr", h("th", ""), h("th", "Name"), h("th", "Controller"), h("th", "Schedule"),
          h("th", "m (kg)"), h("th", "b (N s/m)"), h("th", "alpha"), h("th", "t_w"), h("th", "Description"))),
        tableBody)),
      chosen),
    h("div.row",
      h("label.field.grow", h("span", "Order policy"), policy),
      h("label.field", h("span", "Seed"), h("div.inline", seed, randomSeed)),
      h("label.field", h("span", "Failed slots"), requeue)),
    error,
    h("div.form-buttons", newButton, save),
    h("div.preview-box",
      h("h3", "Order preview"),
      h("div.inline", previewCode, previewButton),
      previewOut));

  root.append(
    h("div.page-head", h("h1", "Protocols"), h("p.muted", "Study designs: conditions, repetitions and how their order is drawn.")),
    h("div.split.editor-heavy",
      h("section.card.list-card", h("div.toolbar", h("strong", "Protocols")),
        h("div.scroll", h("table.table.selectable", { id: "protocols-table" },
          h("thead", h("tr", h("th", "Name"), h("th", "Trials"), h("th", "Policy"), h("th", ""))), list))),
      form));

  function renderLibrary() {
    const locked = Boolean(editing && editing.locked);
    tableBody.replaceChildren(...library.map((c) => {
      const index = selection.indexOf(c.name);
      const box = h("input", { type: "checkbox", checked: index >= 0, disabled: locked, "aria-label": `Include ${c.name}`, dataset: { condition: c.name } });
      box.addEventListener("change", () => {
        if (box.checked) selection.push(c.name);
        else selection = selection.filter((n) => n !== c.name);
        renderLibrary();
      });
      return h("tr", { class: index >= 0 ? "selected" : "" },
        h("td", box, index >= 0 ? h("span.order-no", `#${index + 1}`) : null),
        h("td.code", c.name), h("td", c.controller.toUpperCase()), h("td", c.schedule),
        h("td.num", param(c.m)), h("td.num", param(c.b)), h("td.num", param(c.alpha, 2)),
        h("td.num", c.t_w_s ? `${num(c.t_w_s * 1e3, 0)} ms` : "–"),
        h("td.desc", c.description || ""));
    }));
    const r = Number(reps.value) || 0;
    setText(chosen, selection.length
      ? `${selection.join(", ")} × ${r} = ${selection.length * r} trials per session`
      : "No condition chosen yet.");
    for (const el of [reps, policy, seed, depth, randomSeed]) el.disabled = locked;
  }

  function renderList() {
    list.replaceChildren(...protocols.map((p) => h("tr", {
      class: editing && editing.id === p.id ? "selected" : "",
      dataset: { id: p.id, name: p.name },
      tabIndex: 0,
      onclick: () => edit(p),
      onkeydown: (e) => { if (e.key === "Enter") edit(p); },
    },
    h("td", h("strong", p.name), h("div.muted.small", `${p.conditions.map((c) => c.name).join(", ")} · ${dateTime(p.created_at)}`)),
    h("td.num", `${p.n_slots}`),
    h("td", p.order_policy),
    h("td.nowrap", p.locked ? [
      h("span.badge", { dataset: { tone: "idle" }, title: "A session uses it" }, "locked"), " ",
      h("a", { href: `#/results/${p.id}`, title: "This protocol's results", onclick: (e) => e.stopPropagation() }, "Results"),
    ] : ""))));
    if (!protocols.length) list.append(h("tr", h("td.empty", { colSpan: 4 }, "No protocols yet.")));
  }

  function edit(p) {
    editing = p;
    setText(error, "");
    setText(title, p ? `Protocol ${p.name}` : "New protocol");
    setText(save, p ? "Save changes" : "Create protocol");
    lockNote.hidden = !(p && p.locked);
    name.value = p ? p.name : "";
    description.value = p && p.description ? p.description : "";
    reps.value = p ? p.repetitions : 4;
    policy.value = p ? p.order_policy : "shared";
    requeue.value = p ? p.requeue : "next";
    seed.value = p ? p.seed : "";
    depth.value = p ? (p.target_depth_m * 1e3).toFixed(1) : "5.0";
    selection = p ? p.conditions.map((c) => c.name) : [];
    previewOut.replaceChildren(h("p.muted", p ? "Preview the order a session of this protocol would get now." : "Save the protocol, then preview the order a session would get."));
    renderLibrary();
    renderList();
  }

  async function load() {
    try {
      const [lib, prots] = await Promise.all([
        api("GET", "/conditions", undefined, { what: "Loading the condition library" }),
        api("GET", "/protocols?limit=1000", undefined, { what: "Loading protocols" }),
      ]);
      library = lib.data;
      protocols = prots.data;
      if (editing) editing = protocols.find((p) => p.id === editing.id) || null;
      renderLibrary();
      renderList();
    } catch (err) {
      showError(err);
    }
  }

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    setText(error, "");
    const body = { name: name.value.trim(), description: description.value.trim() || null };
    if (!body.name) {
      setText(error, "Name: give the protocol a name.");
      name.focus();
      return;
    }
    if (!editing || !editing.locked) {
      if (!selection.length) {
        setText(error, "Conditions: tick at least one.");
        return;
      }
      const r = Number(reps.value);
      const d = Number(depth.value);
      if (!Number.isInteger(r) || r < 1 || r > 100) {
        setText(error, "Repetitions: a whole number from 1 to 100.");
        reps.focus();
        return;
      }
      if (!(d >= 0.5 && d <= 50)) {
        setText(error, "Target depth: 0.5 to 50 mm.");
        depth.focus();
        return;
      }
      Object.assign(body, {
        conditions: [...selection],
        repetitions: r,
        order_policy: policy.value,
        requeue: requeue.value,
        target_depth_m: Math.round(d * 100) / 1e5,
      });
      if (seed.value !== "") {
        const s = Number(seed.value);
        if (!Number.isSafeInteger(s) || s < 0) {
          setText(error, `Seed: a whole number from 0 to ${Number.MAX_SAFE_INTEGER}, or empty to let the server draw one.`);
          seed.focus();
          return;
        }
        body.seed = s;
      } else if (!editing) {
        body.seed = null;
      }
    }
    const what = editing ? `Saving protocol ${editing.name}` : `Creating protocol ${body.name}`;
    const saved = await act(what, () => (editing
      ? api("PATCH", `/protocols/${editing.id}`, body, { what })
      : api("POST", "/protocols", body, { what })), { button: save });
    if (!saved) return;
    toast("ok", `Protocol ${saved.name} ${editing ? "saved" : "created"} (seed ${saved.seed}, ${saved.n_slots} trials per session).`);
    editing = saved;
    await load();
    edit(saved);
  });

  reps.addEventListener("input", renderLibrary);
  randomSeed.addEventListener("click", () => {
    seed.value = String(Math.floor(Math.random() * 2 ** 32));
  });
  newButton.addEventListener("click", () => edit(null));
  previewButton.addEventListener("click", async () => {
    if (!editing) {
      previewOut.replaceChildren(h("p.form-error", "Save the protocol first: the preview is computed by the server from the stored design."));
      return;
    }
    const code = previewCode.value.trim();
    // The policy selected now, saved or not: the preview is what Save would give.
    const chosenPolicy = policy.value;
    if (!code && NEEDS_CODE.has(chosenPolicy)) {
      previewOut.replaceChildren(h("p.form-error", `The ${chosenPolicy} policy depends on the participant: give a participant code.`));
      previewCode.focus();
      return;
    }
    const params = new URLSearchParams({ order_policy: chosenPolicy });
    if (code) params.set("participant_code", code);
    const query = `?${params}`;
    const what = `Previewing the order of ${editing.name}`;
    const preview = await act(what, () => api("GET", `/protocols/${editing.id}/preview${query}`, undefined, { what }), { button: previewButton });
    if (!preview) return;
    previewOut.replaceChildren(
      h("ol.order", { id: "pr-order" }, preview.conditions_by_slot.map((c) => h("li", h("span.chip", c)))),
      h("p.muted.small", `Policy ${preview.provenance.policy}, seed ${preview.provenance.seed}${preview.provenance.latin_square_row !== undefined && preview.provenance.latin_square_row !== null ? `, Latin-square row ${preview.provenance.latin_square_row}` : ""}${preview.participant_code ? `, participant ${preview.participant_code}` : ""}. ${chosenPolicy !== editing.order_policy ? " Not saved yet: Save changes to keep this policy." : ""} Nothing is stored.`));
  });

  load();
  return { onReconnect: load };
}
