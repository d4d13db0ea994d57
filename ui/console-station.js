// Station page: the controller process, the robot, the force sensors, the loop's timing, the
// recorder and the prompt page, live from the operator WebSocket; tare, e-stop reset, restart.

import { act, api, ask, dateTime, h, num, resetEstop, setAttr, setText, signed, SUBTASKS, toast } from "./console-core.js";
import { MESSAGE, SUPERVISOR } from "./generated/wire.js";

const get = (obj, path) => path.split(".").reduce((o, k) => (o === null || o === undefined ? undefined : o[k]), obj);

function value(v, digits) {
  if (v === null || v === undefined || v === "") return "–";
  if (typeof v === "number") return Number.isInteger(v) && digits === undefined ? String(v) : num(v, digits ?? 1);
  if (typeof v === "boolean") return v ? "yes" : "no";
  return String(v);
}

/** A card of labelled values, each updated in place from the snapshot. */
function card(title, rows, extra = null) {
  const cells = [];
  const list = h("dl.facts");
  for (const row of rows) {
    const dd = h(`dd${row.big ? ".big" : ""}`, "–");
    list.append(h("dt", row.label), dd);
    cells.push({ row, dd });
  }
  const el = h("section.card", h("h2", title), list, extra);
  return {
    el,
    update(snap) {
      for (const { row, dd } of cells) {
        const v = row.get(snap);
        setText(dd, v === undefined ? "–" : `${row.format ? row.format(v) : value(v, row.digits)}${row.unit && v !== null && v !== undefined ? ` ${row.unit}` : ""}`);
        if (row.tone) setAttr(dd, "data-tone", row.tone(v, snap));
      }
    },
  };
}

export function mount(root) {
  const status = (path) => (snap) => get(snap, `controller.status.${path}`);
  const liveOf = (path) => (snap) => get(snap, `live.${path}`);
  const tareButton = h("button", { type: "button", id: "tare", title: "Zero both force sensors (T)" }, "Tare sensors…");
  const resetButton = h("button.danger", { type: "button", id: "reset", title: "Clear the e-stop and latched faults (R)" }, "Reset e-stop…");
  const restartButton = h("button", { type: "button", id: "restart" }, "Restart controller…");
  let full = null; // GET /api/controller: what the stream does not carry (prompt latency)

  const cards = [
    card("Controller process", [
      { label: "State", get: (s) => get(s, "controller.supervisor.state"), tone: (v, s) => (v === SUPERVISOR.RUNNING && get(s, "controller.reachable") ? "ok" : v === SUPERVISOR.DISABLED ? "idle" : "danger") },
      { label: "Reachable", get: (s) => get(s, "controller.reachable"), tone: (v) => (v ? "ok" : "danger") },
      { label: "PID", get: (s) => get(s, "controller.supervisor.pid") },
      { label: "Robot", get: (s) => get(s, "controller.supervisor.robot") || status("robot.driver")(s) },
      { label: "Restarts", get: (s) => get(s, "controller.supervisor.restarts") },
      { label: "Started", get: (s) => get(s, "controller.supervisor.started_at"), format: dateTime },
      { label: "Last exit", get: (s) => get(s, "controller.supervisor.last_exit") || get(s, "controller.supervisor.last_error") },
      { label: "Version", get: status("version") },
    ], h("div.card-actions", restartButton)),
    card("Safety", [
      { label: "Latched", get: (s) => (status("safety.flags")(s) || []).join(", ") || (status("safety")(s) ? "nothing" : undefined), big: true, tone: (v) => (v === "nothing" ? "ok" : "danger") },
      { label: "Reason", get: status("safety.reason") },
      { label: "Flags now", get: liveOf("safety_flags") },
    ], h("div.card-actions", resetButton)),
    card("Robot", [
      { label: "Driver", get: status("robot.driver") },
      { label: "Fault", get: (s) => status("robot.fault")(s) || (status("robot")(s) ? "none" : undefined), tone: (v) => (v === "none" ? "ok" : "danger") },
      { label: "Position x", get: (s) => scale(liveOf("x_m")(s), 1e3), unit: "mm", format: (v) => signed(v, 2), big: true },
      { label: "Velocity v", get: (s) => scale(liveOf("v_mps")(s), 1e3), unit: "mm/s", format: (v) => signed(v, 1) },
      { label: "Command v_ref", get: (s) => scale(liveOf("v_ref_mps")(s), 1e3), unit: "mm/s", format: (v) => signed(v, 1) },
      { label: "Link", get: (s) => linkText(status("robot.link")(s)) },
    ]),
    card("Force sensors", [
      { label: "Human F_h", get: liveOf("f_h_n"), unit: "N", format: (v) => signed(v, 2), big: true },
      { label: "Interaction F_int", get: liveOf("f_int_n"), unit: "N", format: (v) => signed(v, 2), big: true },
      { label: "Driver", get: status("sensors.driver") },
      { label: "Bias (int, h)", get: (s) => (status("sensors.bias_n")(s) || []).map((b) => num(b, 3)).join(", ") || undefined, unit: "N" },
      { label: "Subtask now", get: (s) => SUBTASKS[liveOf("label")(s)] || "–" },
    ], h("div.card-actions", tareButton)),
    card("Control loop", [
      { label: "Rate", get: status("loop.rate_hz"), unit: "Hz", digits: 0, big: true },
      { label: "Compute p50", get: status("loop.compute_p50_us"), unit: "µs", digits: 0 },
      { label: "Compute p99", get: status("loop.compute_p99_us"), unit: "µs", digits: 0, big: true },
      { label: "Compute max", get: status("loop.compute_max_us"), unit: "µs", digits: 0 },
      { label: "Lateness p99", get: status("loop.lateness_p99_us"), unit: "µs", digits: 0 },
      { label: "Missed deadlines", get: (s) => missed(status("loop")(s)), tone: (v, s) => ((status("loop.missed_fraction")(s) || 0) > 0.01 ? "warn" : "ok") },
      { label: "Cycles", get: status("loop.total_cycles"), digits: 0 },
    ]),
    card("Recorder", [
      { label: "Attached", get: (s) => get(s, "recorder.attached"), tone: (v) => (v ? "ok" : "danger") },
      { label: "Records read", get: (s) => get(s, "recorder.records_read"), digits: 0 },
      { label: "Lost / torn", get: (s) => pair(get(s, "recorder.lost"), get(s, "recorder.torn")), tone: (v) => (v === "0 / 0" ? "ok" : "warn") },
      { label: "Gaps recorded", get: (s) => get(s, "recorder.gaps_recorded"), digits: 0 },
      { label: "Queued", get: (s) => get(s, "recorder.queued"), digits: 0 },
      { label: "Last error", get: (s) => get(s, "recorder.last_error") || "none" },
    ]),
    card("Participant's prompt page", [
      { label: "Showing", get: (s) => promptText(get(s, "prompt")) },
      { label: "Pages open", get: () => (full ? get(full, "prompt.clients") : undefined), digits: 0, tone: (v) => (v > 0 ? "ok" : "warn") },
      { label: "Latency p50 / p99", get: () => latency(full && get(full, "prompt.ack_latency_ms")) },
    ], h("div.card-actions", h("a.button", { href: "/prompt", target: "_blank", rel: "noopener" }, "Open prompt page ↗"))),
  ];
  root.append(h("div.page-head", h("h1", "Station"), h("p.muted", "Live state of the controller, robot and sensors.")),
    h("div.cards", cards.map((c) => c.el)));

  tareButton.addEventListener("click", () => tare(tareButton));
  resetButton.addEventListener("click", () => resetEstop());
  restartButton.addEventListener("click", () => restart(restartButton));

  const refresh = async () => {
    try {
      full = await api("GET", "/controller", undefined, { what: "Reading the controller state" });
    } catch (err) {
      full = null; // the stream's own errors are shown by the header; this is only extra detail
    }
  };
  refresh();
  const timer = setInterval(refresh, 2000);
  return {
    unmount() {
      clearInterval(timer);
    },
    onMessage(msg) {
      if (msg.type !== MESSAGE.STATE) return;
      for (const c of cards) c.update(msg);
      resetButton.disabled = !get(msg, "controller.status.safety.latched");
    },
    onKey(event) {
      const key = event.key.toLowerCase();
      if (key === "t") {
        tare(tareButton);
        return true;
      }
      if (key === "r") {
        resetEstop();
        return true;
      }
      return false;
    },
  };
}

function scale(v, k) {
  return typeof v === "number" ? v * k : v;
}

function pair(a, b) {
  return a === undefined ? undefined : `${a} / ${b}`;
}

function missed(loop) {
  if (!loop) return undefined;
  return `${loop.missed} (${num(100 * (loop.missed_fraction || 0), 2)} %)`;
}

function latency(lat) {
  if (!lat) return "no measurement yet";
  return `${num(lat.p50, 1)} / ${num(lat.p99, 1)} ms`;
}

function linkText(link) {
  if (!link) return "–";
  if (typeof link !== "object") return String(link);
  const parts = [];
  for (const [k, v] of Object.entries(link)) {
    if (typeof v === "number" || typeof v === "string") parts.push(`${k.replace(/_/g, " ")} ${typeof v === "number" ? num(v, 3) : v}`);
    if (parts.length >= 3) break;
  }
  return parts.join(", ") || "–";
}

function promptText(p) {
  if (!p) return undefined;
  return [p.title, p.detail].filter(Boolean).join(" · ") || p.screen;
}

async function tare(button) {
  const answer = await ask({
    title: "Tare the force sensors?",
    body: "Both sensors are zeroed now. Nobody may touch the handle or the tool, and the robot must be still.",
    confirm: "Tare",
  });
  if (!answer.ok) return;
  await act("Tare", () => api("POST", "/controller/tare"), {
    button,
    done: (r) => `Sensors tared${r && r.result && r.result.bias_n ? ` (bias ${r.result.bias_n.map((b) => num(b, 3)).join(", ")} N)` : ""}.`,
  });
}

async function restart(button) {
  const answer = await ask({
    title: "Restart the controller process?",
    body: "The robot is brought to a safe stop, the process ends, and a new one starts. Only possible between trials.",
    confirm: "Restart",
    danger: true,
  });
  if (!answer.ok) return;
  toast("info", "Restarting the controller…");
  await act("Restart controller", () => api("POST", "/controller/restart"), { button, done: "Controller restarted." });
}
