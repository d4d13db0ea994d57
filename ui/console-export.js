// Export page: download the trial database as one SQLite file, or CSV / Parquet tables (zip),
// for chosen sessions or everything. The download carries the operator token in its header,
// so it is fetched here and handed to the browser as a file (with progress).

import { api, bytes, dateTime, h, setText, showError, toast } from "./console-core.js";

const FORMATS = [
  ["sqlite", "SQLite database", "One file with every table; opens with sqlite3, DB Browser, Python, R."],
  ["csv", "CSV tables (zip)", "One CSV file per table, samples included; for spreadsheets and scripts."],
  ["parquet", "Parquet tables (zip)", "Columnar files for pandas, polars, R arrow; typed columns, fast to load."],
];

export function mount(root) {
  const formatBox = h("div.choices", { id: "ex-formats" }, FORMATS.map(([value, label, note], i) => h("label.choice",
    h("input", { type: "radio", name: "format", value, checked: i === 0 }),
    h("span", h("strong", label), h("small.muted", note)))));
  const everything = h("input", { type: "radio", name: "scope", value: "all", id: "ex-all", checked: true });
  const chosenScope = h("input", { type: "radio", name: "scope", value: "some", id: "ex-some" });
  const sessionsBody = h("tbody", { id: "ex-sessions" });
  const download = h("button.primary.big", { type: "button", id: "ex-download" }, "Download");
  const progress = h("progress", { id: "ex-progress", max: 1, value: 0, hidden: true });
  const status = h("p.muted", { id: "ex-status" });
  const last = h("div", { id: "ex-last" });
  root.append(
    h("div.page-head", h("h1", "Export"), h("p.muted", "The trial database, to analyse elsewhere. Exports are consistent snapshots, also while a session runs.")),
    h("div.split",
      h("section.card.editor",
        h("h2", "Format"), formatBox,
        h("h2", "What"),
        h("label.check", everything, " Everything (all sessions, participants, protocols, models)"),
        h("label.check", chosenScope, " Only the sessions ticked in the list"),
        h("div.form-buttons", download),
        progress, status, last),
      h("section.card.list-card", h("div.toolbar", h("strong", "Sessions")),
        h("div.scroll", h("table.table", h("thead", h("tr", h("th", ""), h("th", "#"), h("th", "Participant"), h("th", "Protocol"), h("th", "Status"), h("th", "Trials"), h("th", "Created"))),
          sessionsBody)))));

  let controller = null;

  async function load() {
    try {
      const sessions = (await api("GET", "/sessions?limit=1000", undefined, { what: "Loading sessions" })).data.reverse();
      sessionsBody.replaceChildren(...sessions.map((s) => h("tr",
        h("td", h("input", { type: "checkbox", value: s.id, "aria-label": `Session ${s.id}`, onchange: () => { chosenScope.checked = true; } })),
        h("td.num", s.id), h("td.code", s.participant_code), h("td", s.protocol_name), h("td", s.status),
        h("td.num", `${s.n_completed}/${s.n_slots}`), h("td", dateTime(s.created_at)))));
      if (!sessions.length) sessionsBody.append(h("tr", h("td.empty", { colSpan: 7 }, "No sessions yet.")));
    } catch (err) {
      showError(err);
    }
  }

  download.addEventListener("click", async () => {
    if (controller) {
      controller.abort();
      return;
    }
    const format = root.querySelector('input[name="format"]:checked').value;
    const ids = [...sessionsBody.querySelectorAll("input:checked")].map((el) => el.value);
    if (chosenScope.checked && !ids.length) {
      setText(status, "Tick at least one session, or choose everything.");
      return;
    }
    const query = new URLSearchParams({ format });
    if (chosenScope.checked) for (const id of ids) query.append("session", id);
    controller = new AbortController();
    setText(download, "Cancel download");
    progress.hidden = false;
    progress.removeAttribute("value");
    setText(status, "The server is building the export…");
    const what = `Exporting (${format})`;
    try {
      const response = await api("GET", `/export?${query}`, undefined, { what, raw: true, signal: controller.signal });
      const total = Number(response.headers.get("content-length")) || 0;
      const name = filename(response.headers.get("content-disposition")) || `phrilab-export.${format === "sqlite" ? "sqlite" : "zip"}`;
      const reader = response.body.getReader();
      const parts = [];
      let received = 0;
      for (;;) {
        const { done, value } = await reader.read();
        if (done) break;
        parts.push(value);
        received += value.length;
        if (total) progress.value = received / total;
        setText(status, `Receiving ${bytes(received)}${total ? ` of ${bytes(total)}` : ""}…`);
      }
      const blob = new Blob(parts, { type: response.headers.get("content-type") || "application/octet-stream" });
      const url = URL.createObjectURL(blob);
      const a = h("a", { href: url, download: name, hidden: true });
      document.body.append(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(url), 60000);
      const digest = response.headers.get("repr-digest");
      setText(status, "");
      last.replaceChildren(h("p", { id: "ex-done" }, "Saved ", h("code", name), ` (${bytes(received)})${chosenScope.checked ? ` for session${ids.length > 1 ? "s" : ""} ${ids.join(", ")}` : ", everything"}.`),
        // replaceChildren would print a null child as the text "null": zips have no digest.
        ...(digest ? [h("p.muted.small", { id: "ex-digest" }, `Digest ${digest}`)] : []));
      toast("ok", `Export saved: ${name}.`);
    } catch (err) {
      if (err.name === "AbortError") setText(status, "Download cancelled.");
      else {
        setText(status, err.message);
        showError(err, what);
      }
    } finally {
      controller = null;
      progress.hidden = true;
      setText(download, "Download");
    }
  });

  load();
  return {
    onReconnect: load,
    unmount() {
      if (controller) controller.abort();
    },
  };
}

function filename(disposition) {
  if (!disposition) return null;
  const match = /filename\*?=(?:UTF-8'')?"?([^";]+)"?/i.exec(disposition);
  return match ? decodeURIComponent(match[1]) : null;
}
