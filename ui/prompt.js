// The participant's prompt page: applies every {"type": "prompt"} message from /ws/prompt at
// once, acknowledges it ({"type": "ack", "id"}), and reconnects by itself (exponential backoff
// with jitter; a "Connecting…" screen while offline). No build step; the one import is the
// generated constants (the message types).
//
// Test and benchmark hook (window.phrilabPrompt): `applied` lists every applied message with
// applied_ms (performance.now() right after the DOM was changed) and painted_ms (the next
// animation frame), next to the server's event_mono_ns / detected_mono_ns / published_mono_ns;
// `now()` is performance.now() (clock sync), `render(msg)` draws a message without logging it.
import { MESSAGE } from "./generated/wire.js";

(() => {

  const MAX_LOG = 5000;
  const FIRST_DELAY_MS = 250;
  const MAX_DELAY_MS = 2000;
  const SILENCE_MS = 6500; // the server pings every 2 s; after this long, the link is dead

  const hook = {
    applied: [],
    current: null,
    connected: false,
    connects: 0,
    now: () => performance.now(),
    render: (msg) => render(msg),
  };
  window.phrilabPrompt = hook;

  const body = document.body;
  const title = document.getElementById("title");
  const detail = document.getElementById("detail");
  const bar = document.getElementById("bar");
  const fill = document.getElementById("fill");
  const trial = document.getElementById("trial");
  const offline = document.getElementById("offline");

  let socket = null;
  let delayMs = FIRST_DELAY_MS;
  let lastHeardMs = 0;
  let retryTimer = null;

  // Draw one prompt message (also `phrilabPrompt.render(msg)`: screenshots, kiosk checks).
  function render(msg) {
    body.dataset.screen = msg.screen;
    title.textContent = msg.title || "";
    detail.textContent = msg.detail || "";
    if (typeof msg.progress === "number") {
      bar.hidden = false;
      fill.style.width = `${Math.max(0, Math.min(1, msg.progress)) * 100}%`;
    } else {
      bar.hidden = true;
    }
    trial.textContent = msg.trial ? `Trial ${msg.trial.number} of ${msg.trial.of}` : "";
  }

  function apply(msg) {
    render(msg);
    const entry = {
      id: msg.id,
      screen: msg.screen,
      progress: msg.progress,
      phase: msg.phase,
      cause: msg.cause,
      event_mono_ns: msg.event_mono_ns,
      detected_mono_ns: msg.detected_mono_ns,
      published_mono_ns: msg.published_mono_ns,
      applied_ms: performance.now(),
      painted_ms: null,
    };
    requestAnimationFrame(() => { entry.painted_ms = performance.now(); });
    hook.current = msg;
    hook.applied.push(entry);
    if (hook.applied.length > MAX_LOG) hook.applied.splice(0, hook.applied.length - MAX_LOG);
    send({ type: MESSAGE.ACK, id: msg.id });
  }

  function send(obj) {
    if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify(obj));
  }

  function setOnline(online) {
    hook.connected = online;
    offline.hidden = online;
  }

  function scheduleReconnect() {
    if (retryTimer !== null) return;
    const wait = delayMs * (0.8 + 0.4 * Math.random());
    delayMs = Math.min(delayMs * 2, MAX_DELAY_MS);
    retryTimer = setTimeout(() => { retryTimer = null; connect(); }, wait);
  }

  function connect() {
    const scheme = location.protocol === "https:" ? "wss://" : "ws://";
    let ws;
    try {
      ws = new WebSocket(`${scheme}${location.host}/ws/prompt`);
    } catch (err) {
      scheduleReconnect();
      return;
    }
    socket = ws;
    ws.onopen = () => {
      delayMs = FIRST_DELAY_MS;
      lastHeardMs = performance.now();
      hook.connects += 1;
      setOnline(true);
    };
    ws.onmessage = (event) => {
      lastHeardMs = performance.now();
      let msg;
      try { msg = JSON.parse(event.data); } catch (err) { return; }
      if (msg && msg.type === MESSAGE.PROMPT) apply(msg);
    };
    ws.onclose = () => {
      if (socket === ws) socket = null;
      setOnline(false);
      scheduleReconnect();
    };
    ws.onerror = () => ws.close();
  }

  // A link that died without a close frame (cable, sleep): notice the silence.
  setInterval(() => {
    if (socket && hook.connected && performance.now() - lastHeardMs > SILENCE_MS) socket.close();
  }, 1000);

  // Full screen needs a gesture in a normal browser (a kiosk browser starts full screen).
  const fullscreen = () => {
    if (!document.fullscreenElement && document.documentElement.requestFullscreen) {
      document.documentElement.requestFullscreen().catch(() => {});
    }
  };
  window.addEventListener("click", fullscreen);
  window.addEventListener("keydown", fullscreen);

  setOnline(false);
  connect();
})();
