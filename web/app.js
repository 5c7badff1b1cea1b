// ARMM console: follows WS /ws/telemetry; the panels here, the room in 3D in view3d.js.
"use strict";

const state = { frame: null, workspace: { center_mm: [0, 0, 0], radius_mm: 1300 }, socket: null, frames: 0, bytes: 0,
                me: null, control: null };

// The token: from the URL the daemon printed (?token=…), kept for this tab only, and taken out
// of the address bar so it is not bookmarked or shared by accident.
const TOKEN_KEY = "armm.token";
(function takeToken() {
  const url = new URL(location.href);
  const given = url.searchParams.get("token");
  if (given) {
    sessionStorage.setItem(TOKEN_KEY, given);
    url.searchParams.delete("token");
    history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
})();
function token() { return sessionStorage.getItem(TOKEN_KEY); }
function authHeaders() { const t = token(); return t ? { Authorization: `Bearer ${t}` } : {}; }
window.armm = state;  // for the browser tests and for poking around in the console


function setConnection(text) {
  const el = document.getElementById("conn");
  el.textContent = text;
  el.className = "conn " + text;
}

function connect() {
  setConnection("connecting");
  const proto = location.protocol === "https:" ? "wss" : "ws";
  if (!token()) { setConnection("no token"); showLogin(); return; }
  // a browser cannot set headers on a WebSocket: the token rides as the subprotocol after "armm.bearer"
  const socket = new WebSocket(`${proto}://${location.host}/ws/telemetry`, ["armm.bearer", token()]);
  state.socket = socket;
  socket.onmessage = (message) => {
    state.bytes += message.data.length;  // telemetry received, for the bench (characters ≈ bytes: JSON is ASCII)
    const frame = JSON.parse(message.data);
    if (frame.type === "snapshot") { state.workspace = frame.workspace || state.workspace; state.cameras = frame.cameras || []; }
    state.frame = frame;
    state.frames += 1;
    setConnection("live");
    render(frame);
  };
  socket.onclose = (event) => {
    if (event.code === 1008) { setConnection("token refused"); showLogin(); return; }
    setConnection("offline"); setTimeout(connect, 1000);
  };
  socket.onerror = () => socket.close();
}

function fmt(v, digits = 1) { return v.map((x) => x.toFixed(digits)).join(", "); }

function renderArms(arms) {
  const box = document.getElementById("arms");
  const select = document.getElementById("target-arm");
  for (const arm of arms) {
    let card = document.getElementById(`arm-${arm.name}`);
    if (!card) {
      card = document.createElement("div");
      card.id = `arm-${arm.name}`;
      card.className = "arm";
      card.innerHTML = `<span class="name"></span> <span class="state"></span> <span class="reason"></span>
        <div class="mono">TCP <span class="tcp"></span> mm</div>
        <div class="mono">target <span class="target"></span></div>
        <div class="mono">error <span class="error"></span></div>
        <div class="mono">clearance <span class="clearance"></span></div>
        <div class="mono">planner <span class="qp"></span></div>
        <div class="mono">link <span class="link"></span></div>
        <div class="lamps"><span class="lamp rtde"></span> <span class="lamp program"></span> <span class="lamp stream"></span></div>
        <div class="mono">owner <span class="owner"></span></div>
        <div class="mono">loop <span class="loop"></span></div>
        <div class="arm-commands"><button type="button" class="standby" title="stop where it is, keep the target">standby</button>
          <button type="button" class="resume" title="carry on to the target (from standby, stalled, or emergency standby once the hand is clear)">resume</button>
          <button type="button" class="restart" title="bring a faulted arm's control process back (idle, no target)">restart</button>
          <span class="command-result result"></span></div>`;
      box.appendChild(card);
      for (const command of ["standby", "resume", "restart"]) {
        card.querySelector(`button.${command}`).onclick = async () => {
          const result = await post(`/api/v1/arms/${arm.name}/${command}`);
          card.querySelector(".command-result").textContent = result.ok ? `${command}: accepted (${result.status})`
            : `${command} refused (${result.status}): ${detailText(result.data.detail)}`;
        };
      }
      const option = document.createElement("option");
      option.value = arm.name;
      option.textContent = arm.name;
      select.appendChild(option);
    }
    card.querySelector(".name").textContent = `${arm.name} (${arm.model}, ${arm.tool})`;
    const st = card.querySelector(".state");
    st.textContent = arm.state;
    st.className = `state ${arm.state}`;
    card.querySelector(".reason").textContent = arm.reason;
    card.querySelector(".tcp").textContent = fmt(arm.tcp.position_mm);
    card.querySelector(".target").textContent = arm.target ? fmt(arm.target.position_mm) + " mm" : "none";
    const p = arm.planner;
    card.querySelector(".error").textContent = p ? `${p.position_error_mm.toFixed(2)} mm, ${p.angle_error_deg.toFixed(2)}°` : "-";
    const pair = arm.closest_pair;
    const hand = arm.hand && arm.hand.distance_mm !== null ? `, hand ${arm.hand.distance_mm.toFixed(0)} mm (trigger ${arm.hand.trigger_mm.toFixed(0)})` : "";
    card.querySelector(".clearance").textContent = pair ? `${pair.distance_mm.toFixed(1)} mm (${pair.part} ↔ ${pair.other})${hand}` : `clear${hand}`;
    card.querySelector(".qp").textContent = p ? `${p.qp_status}, ${p.rows} rows (${p.active_rows} active), step ${p.step_us} µs (${p.backend})` : "-";
    const link = arm.link;
    const linkText = card.querySelector(".link");
    linkText.textContent = link ? `${link.state}, ${link.received_per_s} states/s in, ${link.sent_per_s} commands/s out`
      + (link.last_error ? ` (last error: ${link.last_error})` : "") : "-";
    linkText.className = `link ${link ? link.state : ""}`;
    // lamps: a mark and the words, never colour alone
    const lamp = (cls, ok, on, off) => {
      const el = card.querySelector(`.lamp.${cls}`);
      el.textContent = `${ok ? "●" : "○"} ${ok ? on : off}`;
      el.className = `lamp ${cls} ${ok ? "on" : "off"}`;
    };
    lamp("rtde", link && link.state === "connected", "RTDE connected", `RTDE ${link ? link.state : "unknown"}`);
    lamp("program", arm.program_running, "program running", "program stopped");
    lamp("stream", !arm.stream_silent, "states arriving", "state stream silent");
    card.querySelector(".owner").textContent = arm.owner ? `${arm.owner.holder} (${arm.owner.purpose})` : "none";
    const can = { standby: !["estop", "fault", "standby"].includes(arm.state),
                  resume: ["standby", "stalled", "emergency_standby"].includes(arm.state),
                  restart: arm.state === "fault" };
    for (const [command, ok] of Object.entries(can)) card.querySelector(`button.${command}`).disabled = !ok;
    const l = arm.loop;
    card.querySelector(".loop").textContent = l ? `period ${l.last_period_ms.toFixed(2)} ms, step ${l.last_step_us} µs `
      + `(max ${l.max_step_us}), ${l.skipped_samples} skipped, ${l.late_periods} late` : "-";
  }
}

// ---- events, their filters, and the alarms they raise ----------------------------------------------

const LEVELS = { debug: 0, info: 1, warning: 2, error: 3, critical: 4 };
const NOT_ALARMS = new Set(["refusal", "alarm ack", "realtime"]);  // a refusal was answered to its caller
state.events = [];
state.alarms = [];
state.sounds = 0;

function isAlarm(e) { return (LEVELS[e.level] ?? 1) >= LEVELS.warning && !NOT_ALARMS.has(e.kind); }

function renderEvents(events, history) {
  for (const e of events || []) {
    state.events.push(e);
    if (!history && isAlarm(e)) raiseAlarm(e);
  }
  if (state.events.length > 300) state.events.splice(0, state.events.length - 300);
  const sources = document.getElementById("events-source");
  const known = new Set([...sources.options].map((o) => o.value));
  for (const e of events || []) {
    if (!known.has(e.source)) {
      known.add(e.source);
      const option = document.createElement("option");
      option.value = option.textContent = e.source;
      sources.appendChild(option);
    }
  }
  if ((events || []).length) drawEvents();
}

function drawEvents() {
  const level = LEVELS[document.getElementById("events-level").value] ?? 0;
  const source = document.getElementById("events-source").value;
  const list = document.getElementById("events");
  list.innerHTML = "";
  const shown = state.events.filter((e) => (LEVELS[e.level] ?? 1) >= level && (!source || e.source === source));
  for (const e of shown.slice(-100).reverse()) {
    const item = document.createElement("li");
    item.className = `event ${e.level}`;
    // the level in words, not by colour alone
    item.textContent = `${new Date(e.wall_time_s * 1000).toLocaleTimeString()} ${(e.level || "info").toUpperCase()} `
      + `[${e.source}] ${e.message}`;
    list.appendChild(item);
  }
}
document.getElementById("events-level").onchange = drawEvents;
document.getElementById("events-source").onchange = drawEvents;

let audio = null, lastBeep = 0;
function beep(level) {
  const now = performance.now();
  if (now - lastBeep < 1000) return;  // one sound a second, however many alarms come at once
  lastBeep = now;
  state.sounds += 1;
  play(level === "warning" ? [660] : [880, 880]);
}

function play(tones) {
  try {
    audio = audio || new AudioContext();
    if (audio.state === "suspended") audio.resume();
    tones.forEach((hz, i) => {
      const osc = audio.createOscillator(), gain = audio.createGain();
      osc.frequency.value = hz;
      gain.gain.value = 0.08;
      osc.connect(gain).connect(audio.destination);
      osc.start(audio.currentTime + i * 0.3);
      osc.stop(audio.currentTime + i * 0.3 + 0.2);
    });
  } catch (error) { /* no audio device: the banner still says it */ }
}

const MAX_ALARMS = 200;  // open alarms kept (the newest); the banner counts every one
state.alarmsDropped = 0;
function raiseAlarm(e) {
  state.alarms.push(e);
  if (state.alarms.length > MAX_ALARMS) { state.alarms.shift(); state.alarmsDropped += 1; }
  beep(e.level);
  renderAlarm();
}

function renderAlarm() {
  const banner = document.getElementById("alarm");
  const open = state.alarms;
  banner.hidden = open.length === 0;
  if (!open.length) return;
  const worst = open.reduce((a, b) => ((LEVELS[b.level] ?? 1) >= (LEVELS[a.level] ?? 1) ? b : a));
  banner.className = `alarm ${worst.level}`;
  banner.querySelector(".alarm-kind").textContent = worst.level === "warning" ? "WARNING" : "ALARM";
  banner.querySelector(".alarm-text").textContent = `[${worst.source}] ${worst.message}`;
  const more = open.length - 1 + state.alarmsDropped;
  banner.querySelector(".alarm-more").textContent = more > 0 ? `(+${more} more)` : "";
}

document.getElementById("alarm-ack").onclick = async () => {
  if (!state.alarms.length) return;
  const through = Math.max(...state.alarms.map((a) => a.seq));
  const result = await post("/api/v1/alarms/ack", { through_seq: through });
  if (result.ok) {
    state.alarms = state.alarms.filter((a) => a.seq > through);
    state.alarmsDropped = 0;
    renderAlarm();
  } else {
    document.querySelector("#alarm .alarm-more").textContent = `acknowledgement refused (${result.status})`;
  }
};

// ---- the tracker, body by body --------------------------------------------------------------------

// The watchdog (as SlicerIGT's): a body in use (a dynamic obstacle or the hand follows it, the
// catheter's base rides on it, the automatic registration samples it) that stops updating is
// marked in its row and sounds every WATCHDOG_REPEAT_S until it updates again or nobody uses it.
const WATCHDOG_AFTER_S = 0.2, WATCHDOG_REPEAT_S = 2.0;
state.bodySince = {};
state.watchdog = { stale: [], sounds: 0, lastSound: 0 };
function renderTracker(world) {
  const body = document.querySelector("#tracker tbody");
  const now = Date.now() / 1000;
  const rows = [], stale = [];
  for (const b of world.bodies || []) {
    const look = b.lost ? "LOST" : b.valid ? "visible" : "not seen";
    const was = state.bodySince[b.name];
    if (!was || was.look !== look) state.bodySince[b.name] = { look, since: now };
    const since = now - state.bodySince[b.name].since;
    const uses = b.in_use || [];
    let use = uses.length ? `in use: ${uses.join(", ")}` : "";
    if (uses.length && look !== "visible" && since >= WATCHDOG_AFTER_S) {
      stale.push(b.name);
      use = `NOT UPDATING ${since.toFixed(1)} s — ${use}`;
    }
    rows.push([b.name, look, `${since.toFixed(0)} s`, b.valid ? `${b.mean_error_mm.toFixed(3)} mm` : "–", use]);
  }
  const w = state.watchdog;
  w.stale = stale;
  if (stale.length && now - w.lastSound >= WATCHDOG_REPEAT_S) {
    w.lastSound = now;
    w.sounds += 1;
    play([520, 390]);  // falling: a body gone, unlike the alarms' tones
  }
  const text = JSON.stringify(rows.map((r) => [r[0], r[1], r[3], r[4].replace(/[0-9.]+ s —/, "")]));
  const seconds = Math.floor(now);
  if (body.dataset.text === text && body.dataset.second === String(seconds)) return;
  body.dataset.text = text;
  body.dataset.second = String(seconds);
  body.innerHTML = "";
  for (const r of rows) {
    const tr = document.createElement("tr");
    tr.className = r[4].startsWith("NOT UPDATING") ? "stale watchdog" : r[1] === "visible" ? "" : "stale";
    for (const cell of r) { const td = document.createElement("td"); td.textContent = cell; tr.appendChild(td); }
    body.appendChild(tr);
  }
}

function renderObjects(world) {
  const list = document.getElementById("objects");
  const items = (world.objects || []).map((o) => `${o.label} (${o.kind}${o.is_hand ? ", hand" : ""}${o.lost ? ", LOST" : ""})`);
  const text = items.join("|");
  if (list.dataset.text === text) return;
  list.dataset.text = text;
  list.innerHTML = "";
  for (const item of items) {
    const li = document.createElement("li");
    li.textContent = item;
    list.appendChild(li);
  }
}

function esc(text) {
  return String(text).replace(/[&<>"']/g, (ch) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" })[ch]);
}

function renderCatheter(c) {
  if (!c) return;
  const n = (v, unit, digits = 1) => (v === null || v === undefined ? "–" : `${Number(v).toFixed(digits)} ${unit}`);
  document.getElementById("catheter").innerHTML =
    `<div>state <b>${esc(c.state)}</b>${c.reason ? ` <small>(${esc(c.reason)})</small>` : ""}</div>` +
    `<div>coil current <b>${n(c.coil_current_a, "A", 3)}</b> → ${n(c.target_current_a, "A", 3)}</div>` +
    `<div>field at the tip <b>${n(c.field_mt, "mT", 2)}</b></div>` +
    `<div>predicted tip angle <b>${n(c.predicted_angle_deg, "°", 2)}</b></div>` +
    `<div>insertion <b>${n(c.insertion_length_mm, "mm", 2)}</b> of ${n(c.commanded_length_mm, "mm", 2)}` +
    `${c.insertion_error_pct === null || c.insertion_error_pct === undefined ? "" : ` (error ${c.insertion_error_pct.toFixed(2)} %)`}</div>`;
}

function render(frame) {
  renderArms(frame.arms);
  renderEvents(frame.events, frame.type === "snapshot");  // a snapshot's events are history, not alarms
  document.getElementById("estop-state").textContent = frame.estop ? "ESTOP LATCHED" : "";
  if (frame.world) { renderObjects(frame.world); renderTracker(frame.world); }
  renderCatheter(frame.catheter);
  if (window.armmView) window.armmView.update(frame);
  if (window.armmPlots) window.armmPlots.update(frame);
}

async function request(method, path, body) {
  const response = await fetch(path, { method, headers: { "Content-Type": "application/json", ...authHeaders() },
    body: body === undefined ? undefined : JSON.stringify(body) });
  const data = await response.json().catch(() => ({}));
  if (response.status === 401) showLogin();
  return { ok: response.ok, status: response.status, data };
}
function post(path, body) { return request("POST", path, body); }

// ---- login, who holds control, presence ----------------------------------------------------------

function showLogin() { document.getElementById("login").hidden = false; }
document.getElementById("login").onsubmit = (event) => {
  event.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, document.getElementById("login-token").value.trim());
  document.getElementById("login").hidden = true;
  refreshAccess();
  if (!state.socket || state.socket.readyState > 1) connect();  // a socket refused for its token
};

function renderControl() {
  const c = state.control, me = state.me;
  const mine = c && me && c.holder === me.name;
  document.getElementById("me").textContent = me ? `${me.name} (${me.role})` : "";
  document.getElementById("control-state").textContent = !c ? "" : c.holder
    ? `in control: ${c.holder}${mine ? " (you)" : ""}` : "nobody in control";
  const button = document.getElementById("control");
  button.textContent = mine ? "release control" : "take control";
  button.disabled = !me || me.role === "viewer";
}

async function refreshAccess() {
  const me = await request("GET", "/api/v1/access/me");
  state.me = me.ok ? me.data : null;
  const control = await request("GET", "/api/v1/control");
  state.control = control.ok ? control.data : null;
  renderControl();
}

document.getElementById("control").onclick = async () => {
  const mine = state.control && state.me && state.control.holder === state.me.name;
  const result = await request(mine ? "DELETE" : "POST", "/api/v1/control");
  if (result.ok) state.control = result.data;
  else document.getElementById("control-state").textContent = `refused (${result.status}): ${result.data.detail}`;
  renderControl();
};

// While this tab's token holds control, it renews its presence well within the timeout; a tab
// closed or cut off stops renewing, and the daemon puts the arms in standby ("operator absent").
async function presence() {
  const c = state.control;
  if (c && state.me && c.holder === state.me.name) {
    const result = await post("/api/v1/control");
    if (result.ok) state.control = result.data;
  } else if (token()) {
    const control = await request("GET", "/api/v1/control");
    if (control.ok) state.control = control.data;
  }
  renderControl();
  const timeout = state.control && state.control.presence_timeout_s;
  setTimeout(presence, timeout ? Math.max(250, timeout * 1000 / 3) : 2000);
}

// Stopping is one key away, wherever the focus is (Escape; the space bar too, outside a text field);
// resetting the stop asks first.
function estop() { return post("/api/v1/estop"); }
document.getElementById("estop").onclick = estop;
function typing(el) {
  return el && (el.isContentEditable || el.tagName === "TEXTAREA" || el.tagName === "SELECT"
    || (el.tagName === "INPUT" && !["button", "submit", "checkbox", "radio"].includes(el.type)));
}
document.addEventListener("keydown", (event) => {
  if (event.key === "Escape" || (event.key === " " && !typing(document.activeElement))) {
    event.preventDefault();
    estop();
  }
});
const confirmReset = document.getElementById("estop-confirm");
document.getElementById("estop-reset").onclick = () => { confirmReset.hidden = false; };
document.getElementById("estop-reset-cancel").onclick = () => { confirmReset.hidden = true; };
document.getElementById("estop-reset-confirm").onclick = async () => {
  confirmReset.hidden = true;
  await post("/api/v1/estop/reset");
};
for (const button of document.querySelectorAll(".presets button")) {
  button.onclick = () => window.armmView && window.armmView.preset(button.dataset.view);
}
// the gizmo: starts at the arm's TCP, fills the fields as it is dragged; "move" sends it
document.getElementById("target-drag").onclick = () => {
  const view = window.armmView;
  const name = document.getElementById("target-arm").value;
  const arm = state.frame && state.frame.arms.find((a) => a.name === name);
  if (!view || !arm) return;
  if (view.gizmo) { view.stopGizmo(); return; }
  view.startGizmo(arm.tcp.position_mm, (p) => {
    ["x", "y", "z"].forEach((k, i) => { document.getElementById(`target-${k}`).value = p[i]; });
    document.getElementById("target-result").textContent = "not sent: press move to send it";
  });
};

document.getElementById("target-form").onsubmit = async (event) => {
  event.preventDefault();
  if (window.armmView) window.armmView.stopGizmo();
  const name = document.getElementById("target-arm").value;
  const arm = state.frame && state.frame.arms.find((a) => a.name === name);
  if (!arm) return;
  const position_mm = ["x", "y", "z"].map((k) => Number(document.getElementById(`target-${k}`).value));
  const result = await post(`/api/v1/arms/${name}/target`, { position_mm, rotvec_rad: arm.tcp.rotvec_rad });
  showResult("target-result", result);
};

function detailText(detail) { return typeof detail === "string" ? detail : JSON.stringify(detail); }
function showResult(id, result) {
  document.getElementById(id).textContent = result.ok ? `accepted (${result.status})`
    : `refused (${result.status}): ${detailText(result.data.detail)}`;
}

// A deflection is planned and shown first (in 3D and in numbers); only "confirm" sends it.
state.preview = null;
function endPreview() {
  state.preview = null;
  document.getElementById("deflect-preview").hidden = true;
  if (window.armmView) window.armmView.clearPreview();
}
document.getElementById("catheter-form").onsubmit = async (event) => {
  event.preventDefault();
  const body = { angle_deg: Number(document.getElementById("deflect-angle").value),
                 standoff_mm: Number(document.getElementById("deflect-standoff").value) };
  endPreview();
  const result = await post("/api/v1/catheter/deflect/preview", body);
  if (!result.ok) { showResult("catheter-result", result); return; }
  const plan = result.data;
  state.preview = { body, plan };
  const force = plan.force_mn.map((f) => f.toFixed(1)).join(", ");
  document.querySelector("#deflect-preview .preview-text").textContent =
    `plan: ${plan.current_a.toFixed(3)} A at ${plan.standoff_mm.toFixed(0)} mm, tip ${plan.predicted_angle_deg.toFixed(1)}°, `
    + `${plan.field_mt.toFixed(1)} mT, force [${force}] mN, coil at [${plan.coil.position_mm.map((v) => v.toFixed(0)).join(", ")}] mm`;
  document.getElementById("deflect-preview").hidden = false;
  document.getElementById("catheter-result").textContent = "previewed: confirm to carry it out";
  if (window.armmView) window.armmView.showPreview(plan);
};
document.getElementById("deflect-confirm").onclick = async () => {
  if (!state.preview) return;
  const { body } = state.preview;
  endPreview();
  showResult("catheter-result", await post("/api/v1/catheter/deflect", body));
};
document.getElementById("deflect-cancel").onclick = () => {
  endPreview();
  document.getElementById("catheter-result").textContent = "preview cancelled: nothing sent";
};
document.getElementById("insert").onclick = async () => {
  const body = { length_mm: Number(document.getElementById("insert-length").value),
                 speed_mm_s: Number(document.getElementById("insert-speed").value) };
  showResult("catheter-result", await post("/api/v1/catheter/insert", body));
};

// ---- registration: the automatic run, point by point, and its figures -------------------------------

function fixed(v, digits) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }
function renderRegistration(r) {
  const box = document.getElementById("registration");
  box.innerHTML = "";
  const line = (text) => { const div = document.createElement("div"); div.textContent = text; box.appendChild(div); };
  line(`in force: ${r.source}${r.accepted_at ? ` (since ${new Date(r.accepted_at * 1000).toLocaleTimeString()})` : ""}`);
  if (r.unusable) line(`NOT READY: ${r.unusable}`);
  const f = r.figures;
  if (f && f.rms_mm !== undefined) {
    line(`FRE rms ${fixed(f.rms_mm, 3)} mm (max ${fixed(f.max_mm, 3)}), leave-one-out TRE rms ${fixed(f.loo_tre_rms_mm, 3)} mm `
      + `(max ${fixed(f.loo_tre_max_mm, 3)}), rotation error ${fixed(f.rotation_error_deg, 4)}°, ${f.pairs} pairs `
      + `(limits: rms ${r.limits.max_rms_mm} mm, leave-one-out ${r.limits.max_loo_mm} mm)`);
  }
  const a = r.auto;
  if (a.state !== "idle") {
    line(`automatic run: ${a.state}${a.state === "running" ? `, point ${a.point} of ${a.of}` : ""}`
      + `, ${a.pairs.length} sampled${a.error ? ` — ${a.error}` : ""}`);
  }
  if (r.last_refused) line(`last fit refused: ${r.last_refused.error}`);
  if (window.armmView) window.armmView.showRegistration(a.state === "idle" ? [] : a.pairs.map((p) => p.global_mm));
}

async function pollRegistration() {
  let running = false;
  if (token()) {
    const result = await request("GET", "/api/v1/registration/workspace");
    if (result.ok) { state.registration = result.data; renderRegistration(result.data); running = result.data.auto.state === "running"; }
  }
  setTimeout(pollRegistration, running ? 500 : 3000);
}

document.getElementById("registration-form").onsubmit = async (event) => {
  event.preventDefault();
  showResult("registration-result", await post("/api/v1/registration/workspace", { auto: true }));
  pollRegistration();
};
document.getElementById("registration-cancel").onclick = async () => {
  showResult("registration-result", await request("DELETE", "/api/v1/registration/workspace/auto"));
};

if (token()) refreshAccess().then(presence); else presence();
pollRegistration();
connect();
