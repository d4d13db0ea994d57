// The operator console's entry point: sign-in, the header (station, safety and trial state, the
// E-STOP on every page), hash routing between pages (#/station … #/results/3), and the keyboard
// shortcuts.
//
// Pages are modules (console-<page>.js) exporting mount(root, params) -> a controller with any
// of unmount(), onMessage(msg) (every operator WebSocket message, "state" 10 times a second),
// onKey(event) -> true when handled, onReconnect().

import {
  api, auth, dialogOpen, estop, go, live, num, PHASE_TEXT, resetEstop, setAttr, setText, showError, toast,
  typingIn,
} from "./console-core.js";
import * as station from "./console-station.js";
import * as participants from "./console-participants.js";
import * as protocols from "./console-protocols.js";
import * as session from "./console-session.js";
import * as review from "./console-review.js";
import * as models from "./console-models.js";
import * as exporter from "./console-export.js";
import * as results from "./console-results.js";
import { CONTROLLER_PROCESS, ESTOP_BIT, MESSAGE, PHASE, PHASES, SAFETY_NAMES, SUPERVISOR, TRIAL_STATUS } from "./generated/wire.js";

const PAGES = { station, participants, protocols, session, review, models, export: exporter, results };
const ORDER = ["station", "participants", "protocols", "session", "review", "models", "export", "results"];
const DEPTH_PHASES = new Set([PHASES[PHASE.CONTACT], PHASES[PHASE.TARGET]]);

const $ = (id) => document.getElementById(id);
let current = null; // {name, controller}

// ---------------------------------------------------------------------------- routing

function route() {
  const parts = location.hash.replace(/^#\/?/, "").split("/").filter(Boolean);
  const name = PAGES[parts[0]] ? parts[0] : "station";
  const params = parts.slice(1);
  if (current && current.controller && current.controller.unmount) current.controller.unmount();
  const root = $("page");
  root.replaceChildren();
  root.dataset.page = name;
  for (const link of document.querySelectorAll("#nav a[data-page]")) {
    setAttr(link, "aria-current", link.dataset.page === name ? "page" : null);
  }
  let controller = null;
  try {
    controller = PAGES[name].mount(root, params) || {};
  } catch (err) {
    showError(err, `Opening the ${name} page`);
    controller = {};
  }
  current = { name, controller };
  if (live.snapshot && controller.onMessage) controller.onMessage({ ...live.snapshot, type: "state" });
}

// ---------------------------------------------------------------------------- header

function tone(el, value) {
  setAttr(el, "data-tone", value);
}

function updateLink() {
  const status = live.status;
  document.body.dataset.link = status;
  const text = {
    open: "Connected",
    connecting: "Connecting…",
    lost: `Lost · retry ${live.retries}`,
    unauthorized: "Sign in needed",
  }[status];
  setText($("link-text"), text);
  tone($("pill-link"), status === "open" ? "ok" : status === "connecting" ? "warn" : "danger");
  const lost = $("lost");
  lost.hidden = status !== "lost";
  if (status !== "open") {
    // Without the link nothing about the station is known: say so rather than show old values.
    for (const [pill, text] of [["pill-controller", "controller-text"], ["pill-safety", "safety-text"], ["pill-storage", "storage-text"]]) {
      setText($(text), "unknown");
      tone($(pill), "warn");
    }
    setText($("trial-text"), "unknown (no connection)");
    tone($("pill-trial"), "warn");
    document.body.dataset.estop = "unknown";
    $("estop-reset").hidden = true;
  }
  if (status === "lost") {
    const since = live.lostSince ? live.lostSince.toLocaleTimeString() : "";
    setText($("lost-detail"), `${live.statusDetail || "no answer"} (since ${since}); reconnecting by itself, attempt ${live.retries}…`);
  }
}

function updateHeader(snap) {
  const controller = snap.controller || {};
  const sup = controller.supervisor || {};
  const status = controller.status || null;
  const pill = $("pill-controller");
  let text;
  let t;
  if (sup.state === SUPERVISOR.DISABLED) {
    [text, t] = [controller.reachable ? "External · up" : "Not managed", controller.reachable ? "ok" : "warn"];
  } else if (!controller.reachable) {
    [text, t] = [sup.state === SUPERVISOR.RUNNING ? "Unreachable" : (sup.state || "down"), sup.state === SUPERVISOR.STARTING || sup.state === SUPERVISOR.RESTARTING ? "warn" : "danger"];
  } else {
    const rate = status && status.rate_hz ? ` · ${Math.round(status.rate_hz)} Hz` : "";
    [text, t] = [`${sup.state === SUPERVISOR.EXTERNAL ? "External" : "Running"}${rate}`, "ok"];
  }
  setText($("controller-text"), text);
  tone(pill, t);

  const safety = status && status.safety ? status.safety : null;
  const latched = safety ? safety.latched : (snap.live && snap.live.safety_flags) || 0;
  const reset = $("estop-reset");
  if (!controller.reachable) {
    setText($("safety-text"), "unknown");
    tone($("pill-safety"), "warn");
    document.body.dataset.estop = "unknown";
  } else if (latched & ESTOP_BIT) {
    setText($("safety-text"), "E-STOP LATCHED");
    tone($("pill-safety"), "danger");
    document.body.dataset.estop = "latched";
  } else if (latched) {
    const names = Object.entries(SAFETY_NAMES).filter(([bit]) => latched & Number(bit)).map(([, n]) => n);
    setText($("safety-text"), `Stopped: ${names.join(", ")}`);
    tone($("pill-safety"), "danger");
    document.body.dataset.estop = "latched";
  } else {
    setText($("safety-text"), "OK");
    tone($("pill-safety"), "ok");
    document.body.dataset.estop = "clear";
  }
  reset.hidden = !(controller.reachable && latched);

  updateStorage(snap.storage);

  const trial = snap.trial;
  const sess = snap.session;
  const lv = snap.live || {};
  let trialText = "No session";
  let trialTone = "idle";
  if (trial) {
    const phase = PHASE_TEXT[lv.phase] || lv.phase || trial.status;
    const depth = DEPTH_PHASES.has(lv.phase) ? ` · ${num((lv.depth_m || 0) * 1e3, 1)} of ${num(trial.target_depth_m * 1e3, 1)} mm` : "";
    const of = sess ? `/${sess.n_slots}` : "";
    trialText = `${trial.slot + 1}${of} ${trial.condition_name} · ${phase}${depth}`;
    trialTone = trial.status === TRIAL_STATUS.RUNNING ? "live" : "warn";
  } else if (sess) {
    // The same next slot and missing slots as the runner (SessionPublic.next_slot, missing_slots).
    const missing = sess.missing_slots || [];
    const next = sess.next_slot === null || sess.next_slot === undefined ? null : sess.next_slot + 1;
    const where = next !== null ? `next: ${next}` : missing.length ? `missing: ${missing.map((s) => s + 1).join(", ")}` : "all done";
    trialText = `${sess.participant_code} · ${sess.n_completed}/${sess.n_slots} done · ${sess.status === "paused" ? "paused" : where}`;
    trialTone = sess.status === "paused" ? "warn" : "idle";
  }
  setText($("trial-text"), trialText);
  tone($("pill-trial"), trialTone);

  const viewUrl = liveviewUrl(snap);
  const link = $("liveview-link");
  link.hidden = !viewUrl;
  // The live view checks the operator token (server/routes/live.py): hand it over once.
  if (viewUrl) setAttr(link, "href", viewUrl.startsWith("/live/") && auth.token ? `${viewUrl}?token=${encodeURIComponent(auth.token)}` : viewUrl);
}

/** The Storage pill: the recorder's database writes going through, or failing since when. */
function updateStorage(storage) {
  const pill = $("pill-storage");
  if (!storage) {
    setText($("storage-text"), "–");
    tone(pill, "idle");
    return;
  }
  if (storage.ok) {
    setText($("storage-text"), "OK");
    setAttr(pill, "title", "The database takes the recorder's writes");
    tone(pill, "ok");
    return;
  }
  const since = storage.since ? new Date(storage.since).toLocaleTimeString() : "";
  const waiting = storage.waiting_records + storage.waiting_events + storage.waiting_items;
  setText($("storage-text"), `DOWN since ${since} · ${waiting} waiting`);
  setAttr(pill, "title", `Database writes fail: ${storage.error || "unknown error"}. Nothing is lost: samples wait in memory and in the trial log, and are written when storage is back.`);
  tone(pill, "danger");
}

/** The viser live view's address, wherever the server puts it. */
function liveviewUrl(snap) {
  const candidates = [
    snap.liveview, snap.live_view, snap.controller && snap.controller.liveview,
    snap.liveview_url, snap.recorder && snap.recorder.liveview,
  ];
  for (const c of candidates) {
    if (typeof c === "string" && c) return c;
    if (c && typeof c === "object" && typeof c.url === "string" && c.url) return c.url;
  }
  return null;
}

// ---------------------------------------------------------------------------- sign-in

function showSignin(message) {
  const dialog = $("signin");
  setText($("signin-error"), message || "");
  if (!dialog.open) {
    const other = $("dialog");
    if (other.open) other.close();
    dialog.showModal();
  }
  $("signin-token").focus();
}

async function signin(event) {
  event.preventDefault();
  const token = $("signin-token").value.trim();
  if (!token) return;
  auth.set(token);
  try {
    await api("GET", "/controller", undefined, { what: "Sign in" });
  } catch (err) {
    if (err.status !== 401) {
      setText($("signin-error"), err.message);
      return;
    }
    return; // auth.rejected already showed the reason
  }
  $("signin").close();
  $("signin-token").value = "";
  toast("ok", "Signed in.");
  live.restart();
  route();
}

// ---------------------------------------------------------------------------- keys

function onKeyDown(event) {
  if (event.ctrlKey || event.metaKey || event.altKey) return;
  const typing = typingIn(event.target);
  if (event.key === "Escape") {
    if (typing && !dialogOpen()) {
      event.target.blur();
      event.preventDefault();
      return;
    }
    if (!dialogOpen() && current && current.controller.onKey) current.controller.onKey(event);
    return;
  }
  if (typing) return;
  if (event.key === " " || event.code === "Space") {
    event.preventDefault(); // never also click the focused button
    event.stopPropagation();
    if (!event.repeat) estop("Space key");
    return;
  }
  if (dialogOpen()) return; // the dialog's own keys: Enter confirms, Esc cancels
  if (event.key === "?") {
    event.preventDefault();
    $("help").showModal();
    return;
  }
  if (/^[1-8]$/.test(event.key)) {
    event.preventDefault();
    go(`#/${ORDER[Number(event.key) - 1]}`);
    return;
  }
  if (current && current.controller.onKey && current.controller.onKey(event)) event.preventDefault();
}

function onKeyUp(event) {
  if ((event.key === " " || event.code === "Space") && !typingIn(event.target)) {
    event.preventDefault(); // a button reacts to Space on key-up: that must not happen either
    event.stopPropagation();
  }
}

// ---------------------------------------------------------------------------- boot

function boot() {
  auth.init();
  auth.rejected = (detail) => showSignin(detail);
  setText($("station-name"), location.host);
  $("estop").addEventListener("click", () => estop("button"));
  $("estop-reset").addEventListener("click", () => resetEstop());
  $("help-button").addEventListener("click", () => $("help").showModal());
  $("signin-form").addEventListener("submit", signin);
  $("signin").addEventListener("cancel", (event) => event.preventDefault()); // nothing works signed out
  $("signout").addEventListener("click", () => {
    auth.set(null);
    live.restart();
    showSignin("Signed out.");
  });
  window.addEventListener("keydown", onKeyDown, true);
  window.addEventListener("keyup", onKeyUp, true);
  window.addEventListener("hashchange", route);
  live.addEventListener("status", (event) => {
    updateLink();
    if (event.detail.status === "open" && live.connects > 1) {
      toast("ok", "Connection to the station is back.");
      if (current && current.controller.onReconnect) current.controller.onReconnect();
    }
  });
  live.addEventListener("message", (event) => {
    const msg = event.detail;
    if (msg.type === MESSAGE.STATE && live.status === "open") updateHeader(msg);
    if (msg.type === MESSAGE.CONTROLLER && msg.state === CONTROLLER_PROCESS.EXITED) {
      toast("error", `The controller process exited: ${msg.reason || "no reason given"}. The supervisor restarts it.`);
    }
    if (current && current.controller.onMessage) {
      try {
        current.controller.onMessage(msg);
      } catch (err) {
        console.error(err);
      }
    }
  });
  setInterval(updateLink, 1000);
  updateLink();
  if (!auth.token) showSignin("");
  live.connect();
  route();
}

boot();
