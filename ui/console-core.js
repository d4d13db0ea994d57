// The console's plumbing: the operator token, the HTTP API (errors in words), the operator
// WebSocket (reconnects by itself), and small DOM helpers (elements, toasts, dialogs, formats).
// Plain ES module, no dependencies but the generated constants; every page imports what it
// needs from here.

import { CLOSE_UNAUTHORIZED, MESSAGE, SUBTASK_UNKNOWN, SUBTASKS as SUBTASK_NAMES } from "./generated/wire.js";

const TOKEN_KEY = "phrilab.operatorToken";

// ---------------------------------------------------------------------------- the token

/** The operator token: taken once from ?token=, kept in sessionStorage, never left in the URL. */
export const auth = {
  token: null,
  listeners: new Set(),
  init() {
    const url = new URL(location.href);
    const given = url.searchParams.get("token");
    if (given) {
      sessionStorage.setItem(TOKEN_KEY, given);
      url.searchParams.delete("token");
      history.replaceState(history.state, "", url.pathname + url.search + url.hash);
    }
    this.token = sessionStorage.getItem(TOKEN_KEY);
  },
  set(token) {
    this.token = token || null;
    if (this.token) sessionStorage.setItem(TOKEN_KEY, this.token);
    else sessionStorage.removeItem(TOKEN_KEY);
    for (const fn of this.listeners) fn(this.token);
  },
  /** Called when the server refused the token (401): the console asks for a new one. */
  rejected: () => {},
};

// ---------------------------------------------------------------------------- HTTP API

/** An API call that failed; `message` says what went wrong in words. */
export class ApiError extends Error {
  constructor(status, detail, what) {
    super(what ? `${what}: ${detail}` : detail);
    this.status = status;
    this.detail = detail;
    this.what = what;
  }
}

function describeStatus(response) {
  const known = {
    404: "not found",
    413: "request too large",
    500: "internal server error",
    502: "bad gateway",
    503: "service unavailable",
  };
  return `HTTP ${response.status} ${response.statusText || known[response.status] || ""}`.trim();
}

async function errorDetail(response) {
  const type = response.headers.get("content-type") || "";
  try {
    if (type.includes("json")) {
      const body = await response.json();
      if (body && typeof body.detail === "string") return body.detail;
      if (body && body.detail !== undefined) return JSON.stringify(body.detail);
    } else {
      const text = (await response.text()).trim();
      if (text && text.length < 300) return `${describeStatus(response)}: ${text}`;
    }
  } catch (err) {
    // an unreadable body: the status line says enough
  }
  return describeStatus(response);
}

/**
 * One request to /api with a JSON `body` (or a file / bytes as options.body). Resolves to the
 * parsed JSON (null for 204), or to the Response when `raw` is set; rejects with ApiError whose
 * message names the action (`what`) and the cause.
 */
export async function api(method, path, body, { what = "", raw = false, signal, contentType = null, body: rawBody } = {}) {
  const headers = {};
  if (auth.token) headers.Authorization = `Bearer ${auth.token}`;
  let payload;
  if (rawBody !== undefined) {
    headers["Content-Type"] = contentType || "application/octet-stream";
    payload = rawBody;
  } else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(`/api${path}`, { method, headers, body: payload, signal });
  } catch (err) {
    if (err && err.name === "AbortError") throw err;
    throw new ApiError(0, "the server did not answer (is phrilab serve running?)", what);
  }
  if (response.status === 401) {
    const detail = await errorDetail(response);
    auth.rejected(detail);
    throw new ApiError(401, `${detail} (sign in again)`, what);
  }
  if (!response.ok) throw new ApiError(response.status, await errorDetail(response), what);
  if (raw) return response;
  if (response.status === 204) return null;
  return response.json();
}

// ---------------------------------------------------------------------------- live link

const FIRST_RETRY_MS = 300;
const MAX_RETRY_MS = 5000;
const SILENCE_MS = 3500; // state comes 10 times a second, pings every 2 s when idle

/**
 * The operator WebSocket. `status`: connecting | open | lost | unauthorized. Emits "status"
 * and "message" (detail: the parsed message) events; reconnects with backoff after a loss.
 */
export class LiveLink extends EventTarget {
  constructor() {
    super();
    this.status = "connecting";
    this.snapshot = null;
    this.socket = null;
    this.retryMs = FIRST_RETRY_MS;
    this.retries = 0;
    this.lostSince = null;
    this.lastHeard = 0;
    this.timer = null;
    this.connects = 0;
    setInterval(() => this.watch(), 500);
  }

  setStatus(status, detail = "") {
    if (status === "lost" && this.lostSince === null) this.lostSince = new Date();
    if (status === "open") this.lostSince = null;
    const changed = status !== this.status;
    this.status = status;
    this.statusDetail = detail;
    if (changed || status === "lost") {
      this.dispatchEvent(new CustomEvent("status", { detail: { status, detail } }));
    }
  }

  connect() {
    clearTimeout(this.timer);
    this.timer = null;
    if (!auth.token) {
      this.setStatus("unauthorized", "no operator token");
      return;
    }
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    let ws;
    try {
      ws = new WebSocket(`${scheme}${location.host}/ws/operator`);
    } catch (err) {
      this.lost("could not open the WebSocket");
      return;
    }
    this.socket = ws;
    let authorised = false;
    ws.onopen = () => {
      this.lastHeard = performance.now();
      ws.send(JSON.stringify({ type: MESSAGE.AUTH, token: auth.token }));
    };
    ws.onmessage = (event) => {
      this.lastHeard = performance.now();
      let msg;
      try {
        msg = JSON.parse(event.data);
      } catch (err) {
        return;
      }
      if (!msg || typeof msg !== "object") return;
      if (msg.type === MESSAGE.ERROR) {
        this.setStatus("unauthorized", msg.detail || "invalid operator token");
        auth.rejected(msg.detail || "invalid operator token");
        return;
      }
      if (msg.type === MESSAGE.HELLO) {
        authorised = true;
        this.retryMs = FIRST_RETRY_MS;
        this.retries = 0;
        this.connects += 1;
        this.snapshot = msg.state;
        this.setStatus("open");
      } else if (msg.type === MESSAGE.STATE) {
        this.snapshot = msg;
      }
      this.dispatchEvent(new CustomEvent("message", { detail: msg.type === MESSAGE.HELLO ? msg.state : msg }));
    };
    ws.onclose = (event) => {
      if (this.socket === ws) this.socket = null;
      if (event.code === CLOSE_UNAUTHORIZED || this.status === "unauthorized") {
        this.setStatus("unauthorized", event.reason || "invalid operator token");
        return;
      }
      this.lost(authorised ? "the connection closed" : "the server did not answer");
    };
    ws.onerror = () => ws.close();
  }

  lost(why) {
    this.setStatus("lost", why);
    if (this.timer !== null) return;
    const wait = this.retryMs * (0.8 + 0.4 * Math.random());
    this.retryMs = Math.min(this.retryMs * 2, MAX_RETRY_MS);
    this.retries += 1;
    this.timer = setTimeout(() => this.connect(), wait);
  }

  /** A link that died without a close frame (cable pulled, server frozen): notice the silence. */
  watch() {
    if (this.socket && this.status === "open" && performance.now() - this.lastHeard > SILENCE_MS) {
      const ws = this.socket;
      this.socket = null;
      ws.onclose = null;
      ws.close();
      this.lost("no data from the server for a few seconds");
    }
  }

  restart() {
    if (this.socket) {
      const ws = this.socket;
      this.socket = null;
      ws.onclose = null;
      ws.close();
    }
    this.setStatus("connecting");
    this.connect();
  }
}

export const live = new LiveLink();

// ---------------------------------------------------------------------------- DOM helpers

/** h("button.primary", {onclick, disabled}, "Arm") -> an element. Children: nodes or text. */
export function h(spec, attrs = {}, ...children) {
  const [tag, ...classes] = spec.split(".");
  const el = document.createElement(tag || "div");
  if (classes.length) el.className = classes.join(" ");
  if (attrs === null || typeof attrs !== "object" || attrs instanceof Node || Array.isArray(attrs)) {
    children.unshift(attrs);
    attrs = {};
  }
  for (const [key, value] of Object.entries(attrs)) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") {
      el.addEventListener(key.slice(2), value);
    } else if (key === "dataset") {
      Object.assign(el.dataset, value);
    } else if (key === "class") {
      el.className = [el.className, value].filter(Boolean).join(" ");
    } else if (key === "style" && typeof value === "object") {
      Object.assign(el.style, value);
    } else if (key in el && typeof value !== "string") {
      el[key] = value;
    } else {
      el.setAttribute(key, value === true ? "" : value);
    }
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children) {
    if (child === null || child === undefined || child === false) continue;
    if (Array.isArray(child)) append(el, child);
    else el.append(child instanceof Node ? child : String(child));
  }
}

/** Set text only when it changed (keeps the DOM quiet while data streams). */
export function setText(el, text) {
  const value = text === null || text === undefined ? "" : String(text);
  if (el && el.textContent !== value) el.textContent = value;
}

export function setAttr(el, name, value) {
  if (!el) return;
  const v = value === null || value === undefined ? null : String(value);
  if (v === null) {
    if (el.hasAttribute(name)) el.removeAttribute(name);
  } else if (el.getAttribute(name) !== v) {
    el.setAttribute(name, v);
  }
}

// ---------------------------------------------------------------------------- toasts

let toastBox = null;

const ERROR_TOAST_MS = 12000;

/**
 * A message in the corner: kind ok | info | error. Others fade after a few seconds, errors
 * after ERROR_TOAST_MS (the Events panel keeps them; × dismisses earlier).
 */
export function toast(kind, text, { sticky = false, timeoutMs = kind === "error" ? ERROR_TOAST_MS : 4000 } = {}) {
  if (!toastBox) toastBox = document.getElementById("toasts");
  const close = h("button.toast-close", { type: "button", title: "Dismiss", "aria-label": "Dismiss" }, "×");
  const item = h(`div.toast.toast-${kind}`, { role: kind === "error" ? "alert" : "status" },
    h("span.toast-text", text), close);
  const remove = () => item.remove();
  close.addEventListener("click", remove);
  toastBox.append(item);
  while (toastBox.children.length > 6) toastBox.firstElementChild.remove();
  if (!sticky) setTimeout(remove, timeoutMs);
  return item;
}

export function showError(err, what) {
  if (err && err.name === "AbortError") return;
  const text = err instanceof ApiError ? err.message : `${what ? `${what}: ` : ""}${err && err.message ? err.message : err}`;
  console.error(text);
  toast("error", text);
}

/**
 * Run an action, show its error in words, and keep `button` disabled while it runs (no double
 * submits). Resolves to the result, or undefined after an error (already shown).
 */
export async function act(what, fn, { button = null, done = null } = {}) {
  if (button) {
    if (button.dataset.busy) return undefined;
    button.dataset.busy = "1";
    button.setAttribute("aria-busy", "true");
  }
  try {
    const result = await fn();
    if (done) toast("ok", typeof done === "function" ? done(result) : done);
    return result;
  } catch (err) {
    showError(err, what);
    return undefined;
  } finally {
    if (button) {
      delete button.dataset.busy;
      button.removeAttribute("aria-busy");
    }
  }
}

// ---------------------------------------------------------------------------- dialogs

/**
 * A modal question. Resolves to {ok, value}: value is the text typed when `input` is given
 * ({label, value, required, multiline}). Enter confirms (the confirm button has the focus), Esc
 * cancels.
 */
let closeCurrent = null;

export function ask({ title, body = "", confirm = "OK", cancel = "Cancel", danger = false, input = null }) {
  const dialog = document.getElementById("dialog");
  if (closeCurrent) closeCurrent(false); // one question at a time: a new one cancels the old
  return new Promise((resolve) => {
    const field = input
      ? h(input.multiline ? "textarea" : "input", {
        id: "dialog-input",
        maxLength: input.maxLength || 200,
        rows: input.multiline ? 4 : undefined,
        placeholder: input.placeholder || "",
      })
      : null;
    if (field) field.value = input.value || "";
    const error = h("p.dialog-error", { role: "alert" });
    const okButton = h(`button.${danger ? "danger" : "primary"}`, { type: "submit", id: "dialog-confirm" }, confirm);
    const cancelButton = h("button", { type: "button", id: "dialog-cancel" }, cancel);
    const form = h("form", { method: "dialog" },
      h("h2", title),
      body ? (body instanceof Node ? body : h("p", body)) : null,
      field ? h("label.field", { for: "dialog-input" }, h("span", input.label), field) : null,
      error,
      h("div.dialog-buttons", cancelButton, okButton));
    dialog.replaceChildren(form);
    const listening = new AbortController();
    const finish = (ok) => {
      if (closeCurrent !== finish) return;
      closeCurrent = null;
      listening.abort();
      if (dialog.open) dialog.close();
      resolve({ ok, value: field ? field.value.trim() : null });
    };
    closeCurrent = finish;
    const { signal } = listening;
    form.addEventListener("submit", (event) => {
      event.preventDefault();
      if (field && input.required && !field.value.trim()) {
        setText(error, `${input.label} is required`);
        field.focus();
        return;
      }
      finish(true);
    }, { signal });
    cancelButton.addEventListener("click", () => finish(false), { signal });
    dialog.addEventListener("cancel", (event) => {
      event.preventDefault();
      finish(false);
    }, { signal });
    dialog.addEventListener("close", () => finish(false), { signal });
    dialog.showModal();
    (field || okButton).focus();
    if (field && !input.multiline) field.select();
  });
}

export function dialogOpen() {
  return document.querySelector("dialog[open]") !== null;
}

// ---------------------------------------------------------------------------- formats

export function num(value, digits = 1) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "–";
}

export function signed(value, digits = 1) {
  if (typeof value !== "number" || !Number.isFinite(value)) return "–";
  const text = value.toFixed(digits);
  return value > 0 && Number(text) !== 0 ? `+${text}` : text.replace(/^-0(\.0+)?$/, "0$1");
}

export function dateTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  if (Number.isNaN(d.getTime())) return iso;
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} ${pad(d.getHours())}:${pad(d.getMinutes())}`;
}

export function clock(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "–:––.–";
  const m = Math.floor(seconds / 60);
  const s = seconds - 60 * m;
  return `${m}:${s.toFixed(1).padStart(4, "0")}`;
}

export function bytes(n) {
  if (typeof n !== "number") return "–";
  const units = ["B", "kB", "MB", "GB"];
  let i = 0;
  while (n >= 1000 && i < units.length - 1) {
    n /= 1000;
    i += 1;
  }
  return `${n.toFixed(i ? 1 : 0)} ${units[i]}`;
}

/** Local date-time for an <input type="datetime-local"> from an ISO string (or now). */
export function localInput(iso) {
  const d = iso ? new Date(iso) : new Date();
  const shifted = new Date(d.getTime() - d.getTimezoneOffset() * 60000);
  return shifted.toISOString().slice(0, 16);
}

/** Subtask names for people, index = code. */
export const SUBTASKS = SUBTASK_NAMES.map((name) => name[0].toUpperCase() + name.slice(1));

export function subtaskName(code) {
  return SUBTASKS[code] || (code === SUBTASK_UNKNOWN ? "Unknown" : "–");
}

export const PHASE_TEXT = {
  none: "Idle",
  homing: "Homing",
  armed: "START shown",
  driving: "Driving",
  contact: "Drilling",
  target: "RETRACT shown",
  retracted: "Retracted",
  done: "Done",
  aborted: "Aborted",
  faulted: "Faulted",
};

/** Whether keys typed now go into a text field (shortcuts must then stay out of the way). */
export function typingIn(target) {
  if (!target || !(target instanceof Element)) return false;
  if (target.isContentEditable) return true;
  const tag = target.tagName;
  if (tag === "TEXTAREA" || tag === "SELECT") return true;
  if (tag !== "INPUT") return false;
  const type = (target.getAttribute("type") || "text").toLowerCase();
  return !["button", "checkbox", "radio", "submit", "reset", "range", "color", "file"].includes(type);
}

// ---------------------------------------------------------------------------- e-stop and navigation

let estopBusy = false;

/** The software e-stop: at once, no question asked. */
export async function estop(how) {
  if (estopBusy) return;
  estopBusy = true;
  const button = document.getElementById("estop");
  button.dataset.busy = "1";
  try {
    await api("POST", "/controller/estop", { reason: `operator console (${how})` }, { what: "E-STOP" });
    toast("info", "E-stop sent: the robot holds still until the e-stop is reset.");
  } catch (err) {
    toast("error", `E-STOP FAILED: ${err.message}. Use the robot's hardware emergency stop!`);
  } finally {
    estopBusy = false;
    delete button.dataset.busy;
  }
}

export async function resetEstop() {
  const answer = await ask({
    title: "Reset the e-stop?",
    body: "The robot can move again. Check that the participant's hands are off the handle and the workspace is clear.",
    confirm: "Reset e-stop",
    danger: true,
  });
  if (!answer.ok) return;
  await act("Reset e-stop", () => api("POST", "/controller/reset"), { done: "E-stop reset: the robot may move again." });
}

/** Go to a page (#/name/params); the same address again reloads the page. */
export function go(hash) {
  if (location.hash === hash) window.dispatchEvent(new HashChangeEvent("hashchange"));
  else location.hash = hash;
}

// A trial's subtask source in words: "oracle" is the simulation's ground truth.
export function sourceText(source) {
  if (!source) return "not armed yet";
  if (source === "oracle") return "simulation ground truth";
  if (source === "rules") return "rules";
  return source;
}

// 2 -> "2nd", 3 -> "3rd", 11 -> "11th", 22 -> "22nd".
export function ordinal(n) {
  const teen = n % 100 >= 11 && n % 100 <= 13;
  const suffix = teen ? "th" : { 1: "st", 2: "nd", 3: "rd" }[n % 10] || "th";
  return `${n}${suffix}`;
}
