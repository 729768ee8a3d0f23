"""The operator's status page (`GET /`): one server-rendered HTML shell with a little
inline script, nothing loaded from anywhere else (the cell PC has no internet).

The shell itself holds no data and no secret, so it is served to anyone who can reach
the daemon. Its script asks the API for everything, with the bearer token the operator
enters once: the token is kept in the tab's sessionStorage (gone when the tab closes,
never in a cookie, so no other site can make the browser use it) and sent as
`Authorization: Bearer` (the daemon always has one).

Start, the zero check, apply and roll back each ask first in a modal confirmation that
says what will change: that the arm will move (an apply's verification too: to the 20
points above the block), and the correction's versions and each joint's value now and
after. An apply's outcome and the verification it measured show in the run's row.

Live progress comes from the run's server-sent events, read with fetch() (EventSource
cannot send the Authorization header); a report opens from a fetched blob for the same
reason. Every value goes into the page as text (textContent), never as markup.
"""

from __future__ import annotations

import secrets

# The page's own policy: its one inline script (by nonce), the API, blob images; the
# report opened from a blob inherits it (it has no script, only inline styles).
CSP = ("default-src 'none'; script-src 'nonce-{nonce}'; style-src 'unsafe-inline'; "
       "img-src 'self' blob: data:; connect-src 'self'; base-uri 'none'; "
       "form-action 'none'; frame-ancestors 'none'")

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>uscald: cell status</title>
<style>
body{font-family:system-ui,sans-serif;margin:0;color:#222;background:#fafafa}
header{background:#234;color:#fff;padding:.6em 1em;display:flex;gap:1em;align-items:center;
flex-wrap:wrap}
header h1{font-size:1.2em;margin:0}
main{display:grid;grid-template-columns:repeat(auto-fit,minmax(30em,1fr));gap:1em;
padding:1em}
section{background:#fff;border:1px solid #ddd;border-radius:.4em;padding:.6em 1em}
h2{font-size:1.05em;margin:.2em 0 .6em}
table{border-collapse:collapse;width:100%;font-size:.9em}
td,th{border-bottom:1px solid #eee;padding:.25em .4em;text-align:left;vertical-align:top}
.badge{padding:.1em .6em;border-radius:.8em;background:#777;color:#fff;font-size:.9em}
.ok,.succeeded{background:#2a7d2a}.degraded,.failed,.interrupted,.down{background:#b22}
.starting,.queued,.running{background:#247}.cancelled{background:#a60}
.unchanged{background:#2a7d2a}.moved{background:#b22}.inconclusive{background:#a60}
progress{width:100%;height:1.2em}
#message{color:#b22}
button{cursor:pointer}
#history-section{grid-column:1/-1}
#history img{max-width:100%}
.muted{color:#777}
dialog{max-width:44em;border:2px solid #234;border-radius:.4em}
dialog::backdrop{background:rgba(0,0,0,.35)}
#confirm-table td,#confirm-table th{text-align:right}
.change{font-weight:bold}
</style></head>
<body>
<header>
  <h1>uscald: cell status</h1>
  <span id="health" class="badge">...</span>
  <span id="version" class="muted"></span>
  <form id="token-form" autocomplete="off">
    <label>API token <input id="token" type="password" size="24"></label>
    <button id="token-use" type="submit">Use</button>
    <button id="token-forget" type="button">Forget</button>
  </form>
  <span id="message" role="status"></span>
</header>
<main>
<section id="devices-section"><h2>Devices</h2>
  <table><thead><tr><th>device</th><th>link</th><th>where</th><th>reports</th></tr></thead>
  <tbody id="devices"><tr><td colspan="4" class="muted">enter the token</td></tr></tbody>
  </table>
  <p id="links" class="muted"></p>
</section>
<section id="run-section"><h2>Calibration</h2>
  <p><button id="start" type="button">Start a calibration</button>
     <button id="cancel" type="button" disabled>Cancel</button></p>
  <table><tbody>
    <tr><th>run</th><td id="run-id">-</td></tr>
    <tr><th>state</th><td><span id="run-state" class="badge">-</span></td></tr>
    <tr><th>phase</th><td id="run-phase">-</td></tr>
    <tr><th>progress</th><td><progress id="run-progress" max="1" value="0"></progress>
      <span id="run-progress-text">0 %</span></td></tr>
    <tr><th>now</th><td id="run-message">-</td></tr>
    <tr><th>observations</th><td id="run-observations">-</td></tr>
    <tr><th>failure</th><td id="run-failure">-</td></tr>
    <tr><th>applied</th><td id="run-applied">-</td></tr>
  </tbody></table>
</section>
<section id="check-section"><h2>Zero check</h2>
  <p><button id="check-start" type="button">Check the zero</button></p>
  <table><tbody>
    <tr><th>last check</th><td id="check-id">-</td></tr>
    <tr><th>verdict</th><td><span id="check-verdict" class="badge">-</span></td></tr>
    <tr><th>why</th><td id="check-reason">-</td></tr>
    <tr><th>largest change</th><td id="check-change">-</td></tr>
    <tr><th>ended</th><td id="check-ended">-</td></tr>
  </tbody></table>
</section>
<section id="runs-section"><h2>Last runs</h2>
  <table><thead><tr><th>run</th><th>state</th><th>created</th><th>finished</th>
  <th>largest offset</th><th></th></tr></thead><tbody id="runs"></tbody></table>
</section>
<section id="correction-section"><h2>The controller's correction</h2>
  <p>version <span id="correction-version">-</span>
     (persisted: version <span id="correction-persisted">-</span>)</p>
  <p id="correction-values" class="muted">enter the token</p>
  <p><label>roll back to version <select id="rollback-version"></select></label>
     <button id="rollback" type="button" disabled>Roll back</button></p>
</section>
<section id="history-section"><h2>Offsets history</h2>
  <div id="history" class="muted">enter the token</div>
</section>
</main>
<dialog id="confirm">
  <h2 id="confirm-title"></h2>
  <p id="confirm-what"></p>
  <table id="confirm-table"><thead id="confirm-head"></thead><tbody id="confirm-rows"></tbody>
  </table>
  <p><button id="confirm-ok" type="button"></button>
     <button id="confirm-cancel" type="button">Cancel</button></p>
</dialog>
<script nonce="{nonce}">
"use strict";
const API = "/api/v1";
const KEY = "uscald-api-token";
const $ = (id) => document.getElementById(id);
let token = sessionStorage.getItem(KEY) || "";
let following = null;      // the run whose events are being read
let historyKey = null;
let historyUrl = null;
let correction = null;     // GET /offsets: what the controller holds
const JOINTS = ["J1", "J2", "J3", "J4", "J5", "J6"];
const deg = (v) => (v >= 0 ? "+" : "") + v.toFixed(5);

function say(text) { $("message").textContent = text || ""; }
function utc(t) {
  return t ? new Date(t * 1000).toISOString().replace("T", " ").slice(0, 19) + " UTC" : "-";
}
function badge(el, word) { el.textContent = word; el.className = "badge " + word; }

class NeedToken extends Error {}

async function api(path, opts) {
  opts = opts || {};
  const headers = Object.assign({}, opts.headers || {});
  if (token) headers["Authorization"] = "Bearer " + token;
  const r = await fetch(API + path, Object.assign({}, opts, {headers: headers}));
  if (r.status === 401) {
    say(token ? "the token was refused" : "enter the API token");
    throw new NeedToken();
  }
  return r;
}

async function message(r) {
  try { return (await r.json()).message; } catch (e) { return r.statusText; }
}

async function health() {
  try {
    const h = await (await fetch(API + "/health")).json();
    badge($("health"), h.status);
    $("version").textContent = "uscald " + h.version;
    $("links").textContent = h.devices_ok === null ? "" :
      (h.devices_ok ? "links alive" : "links DOWN: " + h.devices_problem) +
      ", checked " + utc(h.devices_checked_at) +
      (h.correction_alarm ? "; CORRECTION ALARM: " + h.correction_alarm : "");
    if (h.active_run && following !== h.active_run) follow(h.active_run);
  } catch (e) { badge($("health"), "unreachable"); }
}

function cell(tr, text) {
  const td = document.createElement("td"); td.textContent = text; tr.appendChild(td);
  return td;
}

function describe(name, r) {
  if (name === "controller" && "mode" in r) {
    return [r.drives_powered === 1 ? "drives on" : "drives OFF", r.mode,
            r.e_stopped === 1 ? "EMERGENCY STOP" : "no e-stop",
            r.in_error === 1 ? "error " + r.error_code : "no error",
            r.in_motion === 1 ? "moving" : "still",
            "correction version " + r.correction_version].join(", ");
  }
  return Object.entries(r).filter(([k]) => k !== "where")
    .map(([k, v]) => k.replace(/_c$/, " (degC)").replaceAll("_", " ") + ": " + v)
    .join(", ") || "-";
}

async function devices() {
  const d = await (await api("/devices")).json();
  const body = $("devices");
  body.replaceChildren();
  for (const dev of d.devices) {
    const tr = document.createElement("tr");
    tr.dataset.device = dev.name;
    cell(tr, dev.name);
    const up = cell(tr, "");
    const b = document.createElement("span");
    badge(b, dev.up === null ? "unknown" : (dev.up ? "ok" : "down"));
    b.textContent = dev.up === null ? "not checked" : (dev.up ? "connected" : "no answer");
    up.appendChild(b);
    cell(tr, dev.where);
    cell(tr, describe(dev.name, dev.reports));
    body.appendChild(tr);
  }
}

function showRun(r) {
  $("run-id").textContent = r.id;
  badge($("run-state"), r.state);
  $("run-phase").textContent = r.phase || "-";
  $("run-progress").value = r.progress || 0;
  $("run-progress-text").textContent = Math.round(100 * (r.progress || 0)) + " %";
  $("run-message").textContent = r.message || "-";
  $("run-observations").textContent = String(r.observations || 0);
  $("run-failure").textContent = r.failure || "-";
  if ("applied" in r) $("run-applied").textContent = appliedText(r.applied);
  $("cancel").disabled = !(r.state === "queued" || r.state === "running");
}

const mm = (v) => v === null || v === undefined ? "-" : v.toFixed(4) + " mm";

// an apply's outcome and the verification it measured after its write
function appliedText(a) {
  if (!a) return "-";
  let t = "version" in a ? "applied as version " + a.version :
    a.auto_refused ? "not applied automatically: " + a.auto_refused :
    a.state === "running" ? "applying" : "apply " + (a.state || "failed") + ": " + a.failed;
  const v = a.verification;
  if (v) {
    t += "; verification measured after the write: max height error " +
      mm(v.max_abs_height_error_mm) + " (limit " + v.limit_mm + " mm), " +
      (v.passed ? "passed" : "FAILED") + "; " + mm(v.nominal_max_abs_height_error_mm) +
      " as the controller's own kinematics reach the points";
    if (v.rolled_back) t += "; rolled back: the controller holds version " + v.version_after;
  }
  return t;
}

function largest(r) {
  if (!r.result) return "-";
  const v = Object.entries(r.result.offsets_deg).reduce(
    (a, b) => Math.abs(b[1]) > Math.abs(a[1]) ? b : a);
  return v[0] + " " + (v[1] >= 0 ? "+" : "") + v[1].toFixed(4) + " deg";
}

async function openReport(id) {
  const w = window.open("", "_blank");   // in the click, so that it is not blocked
  try {
    const r = await api("/calibrations/" + encodeURIComponent(id) + "/report");
    if (!r.ok) { say(await message(r)); if (w) w.close(); return; }
    const url = URL.createObjectURL(new Blob([await r.text()], {type: "text/html"}));
    if (w) w.location = url; else window.location = url;
  } catch (e) { if (w) w.close(); }
}

async function runs() {
  const list = await (await api("/calibrations?limit=20&brief=true")).json();
  const body = $("runs");
  body.replaceChildren();
  for (const r of list) {
    const tr = document.createElement("tr");
    tr.dataset.run = r.id;
    cell(tr, r.id);
    const s = document.createElement("span"); badge(s, r.state);
    cell(tr, "").appendChild(s);
    cell(tr, utc(r.created_at));
    cell(tr, utc(r.finished_at));
    cell(tr, largest(r));
    const b = document.createElement("button");
    b.type = "button"; b.textContent = "report"; b.className = "report";
    b.addEventListener("click", () => openReport(r.id));
    const actions = cell(tr, "");
    actions.appendChild(b);
    const applied = r.applied && "version" in r.applied;
    if (r.applied) {
      tr.dataset.applied = r.applied.state || "";
      const span = document.createElement("span");
      span.className = "applied";
      span.textContent = " " + appliedText(r.applied);
      actions.appendChild(span);
    }
    if (!applied && r.state === "succeeded" && !(r.options && r.options.dry_run) && r.result) {
      const a = document.createElement("button");
      a.type = "button"; a.textContent = "apply"; a.className = "apply";
      a.addEventListener("click", () => applyRun(r).catch((e) => {
        if (!(e instanceof NeedToken)) say(String(e)); }));
      actions.append(" ", a);
    }
    body.appendChild(tr);
  }
  if (list.length && following === null) showRun(list[0]);
  const key = list.map((r) => r.id + ":" + r.state + (r.applied ? ":applied" : "")).join();
  if (key !== historyKey) { historyKey = key; history(key); }
}

async function history(key) {
  const r = await api("/offsets/history.svg");
  if (!r.ok) return;
  const url = URL.createObjectURL(await r.blob());
  const img = document.createElement("img");
  img.alt = "offsets relative to the factory zero by run, and the controller's " +
            "correction by version";
  img.src = url;
  $("history").replaceChildren(img);
  $("history").dataset.runs = key;   // what the plot shows, for a test to wait on
  if (historyUrl) URL.revokeObjectURL(historyUrl);
  historyUrl = url;
}

async function follow(id) {
  following = id;
  let run = null;
  try {
    const r = await api("/calibrations/" + encodeURIComponent(id) + "/events",
                        {headers: {"Accept": "text/event-stream"}});
    const reader = r.body.getReader();
    const dec = new TextDecoder();
    let buf = "";
    for (;;) {
      const {value, done} = await reader.read();
      if (done) break;
      buf += dec.decode(value, {stream: true});
      let cut;
      while ((cut = buf.indexOf("\\n\\n")) >= 0) {
        const chunk = buf.slice(0, cut); buf = buf.slice(cut + 2);
        let ev = null, data = null;
        for (const line of chunk.split("\\n")) {
          if (line.startsWith("event: ")) ev = line.slice(7);
          else if (line.startsWith("data: ")) data = JSON.parse(line.slice(6));
        }
        if (ev === null || data === null) continue;
        if (ev === "state" || ev === "end") { run = Object.assign(run || {}, data); }
        else if (ev === "progress") { run = Object.assign(run || {id: id}, data); }
        else if (ev === "observation") {
          run = run || {id: id};
          run.observations = Math.max(run.observations || 0, data.index + 1);
        }
        if (run) showRun(run);
      }
    }
  } catch (e) {
    if (!(e instanceof NeedToken)) say("the progress stream broke: " + e.message);
  } finally {
    following = null;
    refresh();
  }
}

// A modal confirmation that states what will change: `rows` are [joint, now, after]
// (deg); resolves true on the OK button only.
function confirmChange(title, what, rows, ok) {
  $("confirm-title").textContent = title;
  $("confirm-what").textContent = what;
  const head = $("confirm-head"), body = $("confirm-rows");
  head.replaceChildren(); body.replaceChildren();
  if (rows.length) {
    const tr = document.createElement("tr");
    for (const h of ["joint", "now (deg)", "after (deg)", "change (deg)"]) {
      const th = document.createElement("th"); th.textContent = h; tr.appendChild(th);
    }
    head.appendChild(tr);
    for (const [j, now, after] of rows) {
      const r = document.createElement("tr");
      cell(r, j); cell(r, deg(now)); cell(r, deg(after));
      cell(r, deg(after - now)).className = "change";
      body.appendChild(r);
    }
  }
  $("confirm-ok").textContent = ok;
  const d = $("confirm");
  return new Promise((resolve) => {
    const done = (answer) => () => {
      $("confirm-ok").onclick = null; $("confirm-cancel").onclick = null;
      d.onclose = null; d.close(); resolve(answer);
    };
    $("confirm-ok").onclick = done(true);
    $("confirm-cancel").onclick = done(false);
    d.onclose = done(false);   // Escape
    d.showModal();
  });
}

// every version's values the history knows: its writes, the factory zeros, the current
function versionValues() {
  const known = {0: [0, 0, 0, 0, 0, 0]};
  for (const w of correction.writes || []) {
    if (w.before_deg) known[w.before_version] = w.before_deg;
    if (w.ok && w.after_deg !== null) known[w.after_version] = w.after_deg;
  }
  known[correction.version] = correction.values_deg;
  return known;
}

async function offsets() {
  const r = await api("/offsets");
  if (!r.ok) return;
  correction = await r.json();
  $("correction-version").textContent = String(correction.version);
  $("correction-persisted").textContent = String(correction.persisted_version);
  $("correction-values").className = "";
  $("correction-values").textContent = correction.values_deg
    .map((v, j) => JOINTS[j] + " " + deg(v)).join(", ") + " deg";
  const known = versionValues();
  const sel = $("rollback-version");
  const chosen = sel.value;
  sel.replaceChildren();
  for (const v of correction.recorded_versions.slice().reverse()) {
    if (v === correction.version || !(v in known)) continue;
    const o = document.createElement("option");
    o.value = String(v);
    o.textContent = "version " + v + (v === 0 ? " (factory zeros)" : "");
    sel.appendChild(o);
  }
  if ([...sel.options].some((o) => o.value === chosen)) sel.value = chosen;
  $("rollback").disabled = sel.options.length === 0;
}

async function applyRun(r) {
  await offsets();
  if (!correction) return;
  const now = correction.values_deg;
  const after = r.result.proposed_correction_deg;
  const ok = await confirmChange(
    "Apply run " + r.id + "?",
    "This writes a new correction to the controller (version " + correction.version +
    " becomes version " + (correction.version + 1) + ", read back), then verifies it: " +
    "the arm will move to 20 points 30 mm above the calibration block's top face, twice " +
    "(within the joint limits and the speed cap). Keep the cell clear. Verified within " +
    "the limit: saved on the controller and recorded (version " + correction.version +
    " is kept for a roll back); beyond it, or stopped: version " + correction.version +
    "'s values are put back. The arm's zero changes by the offsets the run found:",
    JOINTS.map((j, i) => [j, now[i], after[i]]), "Write, move the arm and verify");
  if (!ok) { say("not applied"); return; }
  const res = await api("/calibrations/" + encodeURIComponent(r.id) + "/apply", {
    method: "POST", headers: {"Content-Type": "application/json"},
    body: JSON.stringify({why: "applied from the status page"})});
  if (res.status !== 202) { say(await message(res)); return; }
  say("applying run " + r.id + ": the arm moves to the verification points");
  showRun({id: r.id, state: "running", progress: 0});
  await follow(r.id);
  const run = await (await api("/calibrations/" + encodeURIComponent(r.id))).json();
  say("run " + run.id + ": " + appliedText(run.applied));
}

$("rollback").addEventListener("click", async () => {
  try {
    await offsets();
    const v = Number($("rollback-version").value);
    const target = versionValues()[v];
    if (!correction || target === undefined) return;
    const now = correction.values_deg;
    const ok = await confirmChange(
      "Roll back to version " + v + "?",
      "This writes version " + v + "'s values back to the controller as a new " +
      "version: version " + correction.version + " becomes version " +
      (correction.version + 1) + ", read back, saved on the controller and recorded. " +
      "The arm's zero changes by:",
      JOINTS.map((j, i) => [j, now[i], target[i]]), "Roll back");
    if (!ok) { say("not rolled back"); return; }
    const res = await api("/offsets/rollback", {
      method: "POST", headers: {"Content-Type": "application/json"},
      body: JSON.stringify({version: v, why: "rolled back from the status page"})});
    if (!res.ok) { say(await message(res)); return; }
    const c = await res.json();
    say("rolled back to version " + v + "'s values: the controller holds correction " +
        "version " + c.version + " (read back)");
    refresh();
  } catch (e) { if (!(e instanceof NeedToken)) say(String(e)); }
});

// the last zero check (GET /checks?limit=1): its verdict, why, the largest change
async function lastCheck() {
  const r = await api("/checks?limit=1");
  if (!r.ok) return;
  const rows = await r.json();
  if (!rows.length) { $("check-id").textContent = "none yet"; return; }
  const c = rows[0];
  const res = c.result || {};
  $("check-id").textContent = c.id + " (" + c.trigger + ", against run " +
    (c.reference_run || "-") + ")";
  badge($("check-verdict"), c.verdict || c.state);
  $("check-reason").textContent = res.reason || c.failure || c.message || "-";
  $("check-change").textContent = res.largest_change_deg === undefined ? "-" :
    res.largest_change_deg.toFixed(4) + " deg" +
    (res.moved_joints && res.moved_joints.length ? " (" + res.moved_joints.join(", ") + ")" : "");
  $("check-ended").textContent = utc(c.finished_at);
}

async function refresh() {
  try { await Promise.all([devices(), runs(), offsets(), lastCheck()]); say(""); }
  catch (e) { if (!(e instanceof NeedToken)) say(String(e.message || e)); }
}

$("start").addEventListener("click", async () => {
  try {
    const ok = await confirmChange(
      "Start a calibration?",
      "The arm will move: to the taught poses over the calibration block, then through " +
      "the coarse and fine rounds of poses the daemon plans (within the joint limits, " +
      "the workspace and the speed cap). Keep the cell clear. Nothing is written to " +
      "the controller: the run's correction is applied only on its own apply button.",
      [], "Move the arm and measure");
    if (!ok) { say("not started"); return; }
    const r = await api("/calibrations", {method: "POST",
      headers: {"Content-Type": "application/json"},
      body: JSON.stringify({apply: "manual", why: "started from the status page"})});
    if (r.status !== 202) { say(await message(r)); return; }
    const a = await r.json();
    say("");
    showRun({id: a.id, state: a.state, progress: 0});
    follow(a.id);
    refresh();
  } catch (e) { if (!(e instanceof NeedToken)) say(String(e)); }
});

$("check-start").addEventListener("click", async () => {
  try {
    const ok = await confirmChange(
      "Check the zero?",
      "The arm will move: to the taught poses over the calibration block and a few more " +
      "the daemon plans (within the joint limits, the workspace and the speed cap), about " +
      "a minute. Keep the cell clear. Nothing is written to the controller: the check " +
      "only says whether the zero moved since the last calibration.",
      [], "Move the arm and check");
    if (!ok) { say("not started"); return; }
    const r = await api("/checks", {method: "POST",
      headers: {"Content-Type": "application/json"},
      body: JSON.stringify({why: "started from the status page"})});
    if (r.status !== 202) { say(await message(r)); return; }
    const a = await r.json();
    say("zero check " + a.id + " started");
    refresh();
  } catch (e) { if (!(e instanceof NeedToken)) say(String(e)); }
});

$("cancel").addEventListener("click", async () => {
  const id = $("run-id").textContent;
  try {
    const r = await api("/calibrations/" + encodeURIComponent(id) + "/cancel",
                        {method: "POST", headers: {"Content-Type": "application/json"},
                         body: "{}"});
    if (!r.ok) say(await message(r));
  } catch (e) { if (!(e instanceof NeedToken)) say(String(e)); }
});

$("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  token = $("token").value.trim();
  $("token").value = "";
  if (token) sessionStorage.setItem(KEY, token); else sessionStorage.removeItem(KEY);
  refresh(); health();
});
$("token-forget").addEventListener("click", () => {
  token = ""; sessionStorage.removeItem(KEY);
  $("devices").replaceChildren(); $("runs").replaceChildren();
  correction = null; $("rollback-version").replaceChildren(); $("rollback").disabled = true;
  $("correction-values").textContent = "enter the token";
  $("history").textContent = "enter the token";
  say("token forgotten");
});

health(); refresh();
setInterval(health, 2000);
setInterval(refresh, 5000);
</script>
</body></html>
"""


def render_page() -> tuple[str, str]:
    """The page and its Content-Security-Policy, with a fresh script nonce."""
    nonce = secrets.token_urlsafe(16)
    return _PAGE.replace("{nonce}", nonce), CSP.replace("{nonce}", nonce)
