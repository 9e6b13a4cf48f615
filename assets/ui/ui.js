// seesay's page: runs and sessions, live over the events WebSocket.
// No framework: the page is small, and a build step would be one more thing to ship.
// Every value from the service goes into the page as text (h() below), never as HTML.
"use strict";

const KEY_ITEM = "seesay-key";
const STATUSES = ["queued", "running", "succeeded", "failed", "canceled"];
const SESSION_STATUSES = ["active", "closed"];
const PAGE = 50;

// ---- small helpers ---------------------------------------------------------

function h(tag, attrs, ...children) {
  const el = document.createElement(tag);
  for (const [name, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (name.startsWith("on")) el.addEventListener(name.slice(2), value);
    // Through the CSSOM: the page's policy refuses style attributes.
    else if (name === "style") el.style.cssText = value;
    else el.setAttribute(name, value === true ? "" : value);
  }
  append(el, children);
  return el;
}

function svg(tag, attrs, ...children) {
  const el = document.createElementNS("http://www.w3.org/2000/svg", tag);
  for (const [name, value] of Object.entries(attrs || {})) el.setAttribute(name, value);
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : String(child));
  }
}

const short = (id) => (id ? id.slice(0, 8) : "");
const num = (x, digits = 2) => (x === null || x === undefined ? "–" : Number(x).toFixed(digits));
const metres = (x) => (x === null || x === undefined ? "–" : `${Number(x).toFixed(1)} m`);

function when(text) {
  if (!text) return "–";
  const d = new Date(text);
  return isNaN(d) ? text : d.toLocaleString();
}

function badge(text, kind) {
  return h("span", { class: `badge ${kind || text}` }, text);
}

function labels(map) {
  return Object.entries(map || {}).map(([k, v]) => h("span", { class: "tag" }, `${k}:${v}`));
}

function padBadge(pad) {
  if (!pad || pad.safe === null || pad.safe === undefined) return badge("unknown");
  return pad.safe ? badge("safe") : badge("unsafe");
}

// ---- the key and the API ---------------------------------------------------

let key = sessionStorage.getItem(KEY_ITEM);
let keyWaiters = [];

class Unauthorized extends Error {}

function authHeaders() {
  return key ? { Authorization: `Bearer ${key}` } : {};
}

/// Asks for a key; resolves once one is entered.
function askForKey(refused) {
  const dialog = document.getElementById("key-dialog");
  document.getElementById("key-error").hidden = !refused;
  if (!dialog.open) dialog.showModal();
  document.getElementById("key-input").focus();
  return new Promise((resolve) => keyWaiters.push(resolve));
}

function keyEntered(event) {
  event.preventDefault();
  const input = document.getElementById("key-input");
  key = input.value.trim();
  input.value = "";
  sessionStorage.setItem(KEY_ITEM, key);
  document.getElementById("key-dialog").close();
  document.getElementById("forget-key").hidden = false;
  const waiters = keyWaiters;
  keyWaiters = [];
  waiters.forEach((resolve) => resolve());
}

/// A request to the API; on 401 asks for a key and tries again.
async function api(path, options = {}) {
  for (;;) {
    const response = await fetch(path, { ...options, headers: { ...authHeaders(), ...(options.headers || {}) } });
    if (response.status === 401) {
      const hadKey = Boolean(key);
      await askForKey(hadKey);
      continue;
    }
    if (!response.ok) {
      let detail = `${response.status} ${response.statusText}`;
      try {
        const problem = await response.json();
        detail = problem.detail || problem.title || detail;
      } catch (_) {
        // Not a problem document; the status says enough.
      }
      const error = new Error(detail);
      error.status = response.status;
      throw error;
    }
    return response;
  }
}

const getJson = async (path) => (await api(path)).json();
const pause = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/// A run once its row says it ended: an event can come before the row is written.
async function finalRun(id) {
  for (let tries = 0; ; tries++) {
    const run = await getJson(`/v1/runs/${id}`);
    if (STATUSES.slice(2).includes(run.status) || tries === 20) return run;
    await pause(250);
  }
}

/// A session's decision and alert events applied to what was read of it: the events
/// carry what changed, and may come before the session's row is written.
function applySessionEvent(session, event) {
  if (event.type === "decision" && event.number >= (session.decidedNumber || 0)) {
    session.decision = event.decision;
    session.decidedNumber = event.number;
    session.batches = Math.max(session.batches, event.number);
  } else if (event.type === "alert") {
    const { type: _type, session: _session, ...alert } = event;
    const known = session.alerts.some((a) => a.kind === alert.kind && a.batch === alert.batch && a.at === alert.at);
    if (!known) session.alerts = [alert, ...session.alerts].slice(0, 50);
  }
}

/// Takes from a fresh read what events do not carry (status, times, batches posted);
/// the decision and alerts stay as the events made them.
function mergeSession(session, fresh) {
  for (const field of ["status", "last_batch_at", "closed_at", "close_reason", "prompts"]) session[field] = fresh[field];
  session.batches = Math.max(session.batches, fresh.batches);
  if (!session.decision) session.decision = fresh.decision;
  for (const alert of fresh.alerts.slice().reverse()) applySessionEvent(session, { type: "alert", ...alert });
  session.alerts.sort((a, b) => (a.at < b.at ? 1 : a.at > b.at ? -1 : 0));
}

/// Calls `task` once, `ms` after the last of a burst of calls.
function debounced(ms, task) {
  let timer = null;
  return () => {
    clearTimeout(timer);
    timer = setTimeout(task, ms);
  };
}

/// An artifact as an object URL (an <img> cannot send the key itself).
const pictures = new Map();
async function pictureUrl(url) {
  if (!pictures.has(url)) {
    const blob = await (await api(url)).blob();
    pictures.set(url, URL.createObjectURL(blob));
  }
  return pictures.get(url);
}

function socketUrl(path) {
  const url = new URL(path, location.href);
  url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
  if (key) url.searchParams.set("access_token", key);
  return url.toString();
}

// ---- the events WebSocket, shared by every view --------------------------

const listeners = new Set();
let socket = null;
let retry = 500;

function connect() {
  const live = document.getElementById("live");
  socket = new WebSocket(socketUrl("/v1/events"));
  socket.onopen = () => {
    retry = 500;
    live.textContent = "live";
    live.className = "live on";
  };
  socket.onmessage = (message) => {
    let event;
    try {
      event = JSON.parse(message.data);
    } catch (_) {
      return;
    }
    listeners.forEach((listener) => listener(event));
  };
  socket.onclose = () => {
    live.textContent = "reconnecting";
    live.className = "live off";
    // A refused key closes the socket at once: ask the API, which asks for a key.
    api("/v1/runs?limit=1").catch(() => {}).finally(() => setTimeout(connect, retry));
    retry = Math.min(retry * 2, 10000);
  };
}

function listen(listener) {
  listeners.add(listener);
  return () => listeners.delete(listener);
}

// ---- views -----------------------------------------------------------------

let leave = () => {};

function show(...children) {
  const view = document.getElementById("view");
  view.replaceChildren(...children.flat());
}

function failed(error) {
  show(h("p", { class: "error" }, `Could not load: ${error.message}`), h("p", {}, h("a", { href: "#/" }, "Back to the list")));
}

async function route() {
  leave();
  leave = () => {};
  const path = location.hash.replace(/^#/, "") || "/";
  const run = path.match(/^\/runs\/([0-9a-f-]{36})$/i);
  const session = path.match(/^\/sessions\/([0-9a-f-]{36})$/i);
  try {
    if (run) await runView(run[1]);
    else if (session) await sessionView(session[1]);
    else await listView(new URLSearchParams(path.split("?")[1] || ""));
  } catch (error) {
    failed(error);
  }
}

// -- the list

function parseLabels(text) {
  return text.split(/[\s,]+/).filter((pair) => /^[^:]+:.+$/.test(pair));
}

function matches(item, status, pairs) {
  if (status && item.status !== status) return false;
  return pairs.every((pair) => {
    const at = pair.indexOf(":");
    return (item.labels || {})[pair.slice(0, at)] === pair.slice(at + 1);
  });
}

function runRow(run, fresh) {
  const result = run.result;
  const zones = result ? result.zones.length : null;
  const progress = run.status === "running"
    ? h("div", { class: "progress", title: run.progress.stage || "" }, h("span", { style: `width:${Math.round(run.progress.fraction * 100)}%` }))
    : null;
  return h("tr", { "data-run": run.id, class: fresh ? "fresh" : null },
    h("td", { class: "mono" }, h("a", { href: `#/runs/${run.id}` }, short(run.id))),
    h("td", {}, badge(run.status), progress),
    h("td", {}, when(run.created_at)),
    h("td", {}, run.options.method),
    h("td", {}, `${run.frames.count} × ${run.frames.width}×${run.frames.height}`),
    h("td", {}, result ? padBadge(result.pad) : run.error ? h("span", { class: "error" }, run.error.code) : "–"),
    h("td", {}, zones === null ? "–" : String(zones)),
    h("td", {}, result && result.warnings.length ? String(result.warnings.length) : ""),
    h("td", {}, labels(run.labels), run.session ? h("a", { class: "tag", href: `#/sessions/${run.session.session}` }, `session #${run.session.number}`) : null),
  );
}

function sessionRow(session, fresh) {
  const decision = session.decision;
  return h("tr", { "data-session": session.id, class: fresh ? "fresh" : null },
    h("td", { class: "mono" }, h("a", { href: `#/sessions/${session.id}` }, short(session.id))),
    h("td", {}, badge(session.status)),
    h("td", {}, when(session.created_at)),
    h("td", {}, when(session.last_batch_at)),
    h("td", {}, String(session.batches)),
    h("td", {}, decision ? decision.aim : "–"),
    h("td", {}, session.alerts.length ? `${session.alerts[0].kind} (${session.alerts.length})` : ""),
    h("td", {}, labels(session.labels)),
  );
}

function table(headings, rows, empty) {
  const body = h("tbody", {}, rows);
  const el = h("div", { class: "scroll" },
    h("table", {}, h("thead", {}, h("tr", {}, headings.map((t) => h("th", {}, t)))), body),
    h("p", { class: "muted empty", hidden: rows.length > 0 }, empty));
  return { el, body };
}

async function listView(params) {
  const status = STATUSES.includes(params.get("status")) ? params.get("status") : "";
  const labelText = params.get("label") || "";
  const pairs = parseLabels(labelText);
  const query = new URLSearchParams({ limit: String(PAGE) });
  if (status) query.set("status", status);
  pairs.forEach((pair) => query.append("label", pair));
  const sessionQuery = new URLSearchParams({ limit: "20" });
  pairs.forEach((pair) => sessionQuery.append("label", pair));
  const [runs, sessions] = await Promise.all([
    getJson(`/v1/runs?${query}`),
    getJson(`/v1/sessions?${sessionQuery}`),
  ]);

  const statusSelect = h("select", { name: "status", id: "filter-status" },
    h("option", { value: "" }, "any"), STATUSES.map((s) => h("option", { value: s, selected: s === status }, s)));
  const labelInput = h("input", { name: "label", id: "filter-label", value: labelText, placeholder: "key:value key:value" });
  const filters = h("form", {
    class: "filters",
    onsubmit: (event) => {
      event.preventDefault();
      const next = new URLSearchParams();
      if (statusSelect.value) next.set("status", statusSelect.value);
      if (labelInput.value.trim()) next.set("label", labelInput.value.trim());
      location.hash = `#/?${next}`;
    },
  },
  h("label", {}, "Status", statusSelect),
  h("label", {}, "Labels", labelInput),
  h("button", { type: "submit" }, "Filter"));

  const runTable = table(["Run", "Status", "Created", "Method", "Frames", "Pad", "Zones", "Warnings", "Labels"],
    runs.runs.map((run) => runRow(run)), "No runs yet: they appear here as they are posted.");
  runTable.body.id = "runs";
  const sessionTable = table(["Session", "Status", "Opened", "Last batch", "Batches", "Aim", "Latest alert", "Labels"],
    sessions.sessions.map((s) => sessionRow(s)), "No sessions.");
  sessionTable.body.id = "sessions";
  show(filters, h("h2", {}, "Runs"), runTable.el, h("h2", {}, "Sessions"), sessionTable.el);

  const fetching = new Set();
  async function refreshRun(id, ended) {
    if (fetching.has(id)) return;
    fetching.add(id);
    try {
      placeRun(ended ? await finalRun(id) : await getJson(`/v1/runs/${id}`));
    } catch (_) {
      // Deleted in the meantime: nothing to show.
    } finally {
      fetching.delete(id);
    }
  }
  function placeRun(run) {
    const old = runTable.body.querySelector(`tr[data-run="${run.id}"]`);
    if (!matches(run, status, pairs)) {
      if (old) old.remove();
      return;
    }
    const row = runRow(run, true);
    if (old) old.replaceWith(row);
    else runTable.body.prepend(row);
    while (runTable.body.children.length > PAGE) runTable.body.lastElementChild.remove();
    runTable.el.querySelector(".empty").hidden = true;
  }
  const known = new Map(sessions.sessions.map((s) => [s.id, Promise.resolve(s)]));
  async function sessionEvent(event) {
    const id = event.session;
    if (!known.has(id)) known.set(id, getJson(`/v1/sessions/${id}`).catch(() => null));
    const session = await known.get(id);
    if (!session || !matches(session, "", pairs)) return;
    applySessionEvent(session, event);
    const old = sessionTable.body.querySelector(`tr[data-session="${id}"]`);
    const row = sessionRow(session, true);
    if (old) old.replaceWith(row);
    else sessionTable.body.prepend(row);
    sessionTable.el.querySelector(".empty").hidden = true;
  }
  leave = listen((event) => {
    if (event.session) {
      sessionEvent(event);
      return;
    }
    if (!event.run_id) return;
    if (event.type === "result") placeRun(event.run);
    else if (event.type === "status") refreshRun(event.run_id, false);
    else if (event.type === "error") refreshRun(event.run_id, true);
    else if (event.type === "stage") {
      const bar = runTable.body.querySelector(`tr[data-run="${event.run_id}"] .progress span`);
      if (bar) bar.style.width = `${Math.round(event.progress * 100)}%`;
    }
  });
}

// -- one run

/// Pictures that draw the zones themselves.
const DRAWS_ZONES = ["ranked_overlay", "candidates_overlay", "no_candidate_overlay"];

/// The picture, with the zones drawn over it numbered by rank where it does not draw them,
/// and `aim` (a session's chosen zone) marked on any picture.
function zonePicture(run, artifact, zones, aim) {
  const img = h("img", { alt: artifact.name, id: "picture" });
  pictureUrl(artifact.url).then((url) => {
    img.src = url;
  }).catch((error) => {
    img.replaceWith(h("p", { class: "error" }, `The picture could not be loaded: ${error.message}`));
  });
  const overlay = svg("svg", {
    viewBox: `0 0 ${run.frames.width} ${run.frames.height}`,
    preserveAspectRatio: "none",
    id: "zones",
  });
  const size = Math.max(14, run.frames.width / 40);
  for (const zone of DRAWS_ZONES.includes(artifact.name) ? [] : zones) {
    overlay.append(
      svg("circle", { cx: zone.cx, cy: zone.cy, r: zone.r, class: zone.rank === 1 ? "best" : "", "data-rank": zone.rank }),
      svg("text", { x: zone.cx, y: zone.cy + size / 3, "text-anchor": "middle", "font-size": size }, String(zone.rank)),
    );
  }
  if (aim) {
    overlay.append(
      svg("circle", { cx: aim.cx, cy: aim.cy, r: aim.r, class: "aim", id: "aim-mark" }),
      // Kept inside the picture: above the ring, or below it near the top edge.
      svg("text", {
        x: Math.min(Math.max(aim.cx, size * 3), run.frames.width - size * 3),
        y: aim.cy - aim.r - size / 3 > size ? aim.cy - aim.r - size / 3 : aim.cy + aim.r + size,
        "text-anchor": "middle",
        "font-size": size,
      }, "drop here"),
    );
  }
  return h("div", { class: "picture" }, img, overlay);
}

function facts(pairs) {
  return h("dl", { class: "facts" }, pairs.filter(([, v]) => v !== undefined && v !== null && v !== "")
    .map(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]));
}

function padCard(pad) {
  const ground = pad.ground;
  return h("div", { class: "card", id: "pad" }, h("h2", {}, "Pad"), facts([
    ["Verdict", padBadge(pad)],
    ["Judged by", pad.source],
    ["Confidence", pad.confidence == null ? null : num(pad.confidence)],
    ["Box (px)", pad.bbox ? pad.bbox.map((x) => Math.round(x)).join(", ") : null],
    ["Distance", ground ? metres(ground.distance_m) : null],
    ["Forward / right", ground ? `${metres(ground.forward_m)} / ${metres(ground.right_m)}` : null],
    ["Size", ground ? metres(ground.size_m) : null],
  ]));
}

function zoneTable(zones) {
  const metric = zones.some((z) => z.ground);
  const headings = ["#", "Centre (px)", "Radius (px)", "Safe", "Source"];
  if (metric) headings.push("Distance", "Forward / right", "Radius", "Clearance");
  headings.push("Why");
  const rows = zones.map((z) => h("tr", { "data-zone": z.rank },
    h("td", {}, String(z.rank)),
    h("td", {}, `${Math.round(z.cx)}, ${Math.round(z.cy)}`),
    h("td", {}, String(Math.round(z.r))),
    h("td", {}, num(z.safe_ratio)),
    h("td", {}, z.source),
    metric ? [
      h("td", {}, z.ground ? metres(z.ground.distance_m) : "–"),
      h("td", {}, z.ground ? `${metres(z.ground.forward_m)} / ${metres(z.ground.right_m)}` : "–"),
      h("td", {}, z.ground ? metres(z.ground.radius_m) : "–"),
      h("td", {}, z.ground ? metres(z.ground.clearance_m) : "–"),
    ] : null,
    h("td", {}, z.reason)));
  return table(headings, rows, "No zone is safe enough.").el;
}

function eventText(event) {
  switch (event.type) {
    case "status": return event.status;
    case "stage": return `${event.stage} ${event.state}${event.state === "finished" ? ` in ${num(event.elapsed_ms, 1)} ms` : ""}`;
    case "result": return "result";
    case "error": return `${event.code}: ${event.message}`;
    default: return event.type;
  }
}

async function runView(id) {
  let run = await getJson(`/v1/runs/${id}`);
  const events = h("ol", { class: "events", id: "events" });
  const body = h("div", {});
  let chosen = "ranked_overlay";

  function render() {
    const result = run.result;
    const parts = [];
    const header = facts([
      ["Status", badge(run.status)],
      ["Method", run.options.method],
      ["Created", when(run.created_at)],
      ["Finished", run.finished_at ? when(run.finished_at) : null],
      ["Frames", `${run.frames.count} × ${run.frames.width}×${run.frames.height}`],
      ["Attempts", String(run.attempts)],
      ["Preference", run.options.preference || null],
      ["Session", run.session ? h("a", { href: `#/sessions/${run.session.session}` }, `${short(run.session.session)} batch ${run.session.number}`) : null],
      ["Labels", Object.keys(run.labels).length ? labels(run.labels) : null],
    ]);
    if (run.error) parts.push(h("p", { class: "error", id: "run-error" }, `${run.error.code}: ${run.error.message}`));
    if (!result) {
      parts.push(h("div", { class: "card" }, header, run.status === "running" || run.status === "queued"
        ? h("p", { class: "muted" }, `Under way: ${run.progress.stage || run.status}, ${Math.round(run.progress.fraction * 100)} %`) : null));
      body.replaceChildren(...parts);
      return;
    }
    const artifacts = result.artifacts;
    const artifact = artifacts.find((a) => a.name === chosen) || artifacts[0];
    const buttons = h("div", { class: "pictures", id: "artifacts" }, artifacts.map((a) => h("button", {
      class: a.name === artifact.name ? "active" : null,
      "data-artifact": a.name,
      onclick: () => {
        chosen = a.name;
        render();
      },
    }, a.name.replace(/_/g, " "))));
    const left = h("div", {},
      artifact ? zonePicture(run, artifact, result.zones) : h("p", { class: "muted" }, "No pictures."),
      buttons,
      h("h2", {}, "Zones"), zoneTable(result.zones));
    const timings = Object.entries(result.timings_ms).map(([k, v]) => [k, `${num(v, 1)} ms`]);
    const coverage = result.coverage;
    const right = h("div", {},
      padCard(result.pad),
      result.warnings.length ? h("div", { class: "card" }, h("h2", {}, "Warnings"),
        h("ul", { class: "plain warnings", id: "warnings" }, result.warnings.map((w) => h("li", {}, h("b", {}, w.code), " ", w.message)))) : null,
      h("div", { class: "card" }, header),
      h("div", { class: "card" }, h("h2", {}, "What was checked"), facts([
        ["Geometry", coverage.geometry.checked ? `yes${coverage.geometry.depth ? ` (${coverage.geometry.depth} depth)` : ""}` : "no"],
        ["Semantic", coverage.semantic.checked ? `yes${coverage.semantic.source ? ` (${coverage.semantic.source})` : ""}` : "no"],
        ["VLM", coverage.vlm ? "yes" : "no"],
        ["Not seen", coverage.unseen.length ? coverage.unseen.join(", ") : null],
        ["Drop radius", result.drop_radius_m ? metres(result.drop_radius_m) : `${Math.round(result.radius_px)} px`],
        ["Unsafe share", result.unsafe_fraction == null ? null : num(result.unsafe_fraction)],
      ])),
      result.scene_description || result.reasoning ? h("div", { class: "card" }, h("h2", {}, "The VLM's view"), facts([
        ["Scene", result.scene_description],
        ["Future", result.future_prediction],
        ["Reasoning", result.reasoning],
      ])) : null,
      h("div", { class: "card" }, h("h2", {}, "Timings"), facts(timings)));
    parts.push(h("div", { class: "grid" }, left, right));
    body.replaceChildren(...parts);
  }

  render();
  show(h("h1", {}, `Run ${run.id}`), body, h("h2", {}, "Events"), events);

  // The run's own events: its history replayed, then live, closing after the last.
  const ws = new WebSocket(socketUrl(`/v1/runs/${id}/events`));
  ws.onmessage = (message) => {
    const event = JSON.parse(message.data);
    events.append(h("li", { "data-type": event.type }, h("span", { class: "mono" }, `#${event.seq} `), eventText(event)));
    if (event.type === "result") {
      run = event.run;
      render();
    } else if (event.type === "error" || event.type === "status") {
      (event.type === "error" ? finalRun(id) : getJson(`/v1/runs/${id}`)).then((fresh) => {
        run = fresh;
        render();
      }).catch(() => {});
    }
  };
  leave = () => ws.close();
}

// -- one session

function decisionCard(decision) {
  if (!decision) return h("div", { class: "card", id: "decision" }, h("h2", {}, "Decision"), h("p", { class: "muted" }, "No batch decided yet."));
  const zone = decision.zone;
  const ground = zone && zone.ground;
  return h("div", { class: "card", id: "decision" }, h("h2", {}, "Decision"), facts([
    ["Aim", h("b", { id: "aim" }, decision.aim)],
    ["Why", decision.reason],
    ["Pad", [padBadge(decision.pad), ` by ${decision.pad.source}`, decision.pad.remembered_hazard ? " (a hazard is remembered on it)" : ""]],
    ["Zone", zone ? `(${zone.at.map((x) => num(x, 1)).join(", ")}) r ${num(zone.radius, 1)} on the ${zone.plane} plane, safe ${num(zone.safe_ratio)}` : null],
    ["Distance", ground ? metres(ground.distance_m) : null],
    ["North / east", ground && ground.north_m != null ? `${metres(ground.north_m)} / ${metres(ground.east_m)}` : null],
    ["Held", `${decision.held_batches} ${decision.held_batches === 1 ? "batch" : "batches"} since ${when(decision.changed_at)}`],
    ["Challenger", decision.challenger ? `safe ${num(decision.challenger.safe_ratio)} for ${decision.challenger.batches} batches` : null],
    ["VLM last ran", decision.vlm_at ? when(decision.vlm_at) : "not yet"],
    ["Batch", h("a", { href: `#/runs/${decision.batch}` }, short(decision.batch))],
  ]));
}

function alertItem(alert) {
  return h("li", { "data-kind": alert.kind }, h("b", {}, alert.kind), ` ${when(alert.at)}: ${alert.detail} `,
    h("a", { href: `#/runs/${alert.batch}` }, short(alert.batch)));
}

/// One batch in a session's history: from its run, or from its decision event.
function historyRow(batch) {
  const d = batch.decision;
  const target = !d ? "–" : d.aim === "zone" && d.zone
    ? `zone (${d.zone.at.map((x) => num(x, 1)).join(", ")})`
    : d.aim;
  return h("tr", { "data-number": batch.number },
    h("td", {}, h("a", { href: `#/runs/${batch.run}` }, `#${batch.number}`)),
    h("td", {}, batch.status ? badge(batch.status) : null),
    h("td", {}, target),
    h("td", {}, d ? padBadge(d.pad) : "–"),
    h("td", {}, d ? `${d.reason}${batch.changed ? " (changed)" : ""}${batch.amended ? " (VLM)" : ""}` : ""),
    h("td", {}, batch.latency_ms ? `${num(batch.latency_ms, 0)} ms` : ""));
}

/// Puts a batch's row in its place, newest first.
function placeHistory(body, batch) {
  const row = historyRow(batch);
  const old = body.querySelector(`tr[data-number="${batch.number}"]`);
  if (old) {
    old.replaceWith(row);
    return;
  }
  const later = [...body.children].find((r) => Number(r.dataset.number) < batch.number);
  body.insertBefore(row, later || null);
}

async function sessionView(id) {
  let session = await getJson(`/v1/sessions/${id}`);
  const runs = await getJson(`/v1/runs?session=${id}&limit=50`);
  const history = table(["Batch", "Run", "Aim", "Pad", "Why", "Decided in"], [], "No batch yet.");
  history.body.id = "history";
  const fromRun = (run) => ({ number: run.session.number, run: run.id, status: run.status, decision: run.decision });
  runs.runs.forEach((run) => placeHistory(history.body, fromRun(run)));
  history.el.querySelector(".empty").hidden = runs.runs.length > 0;
  const body = h("div", {});
  let shownBatch = null;
  const picture = h("div", {});

  async function showBatch(decision) {
    if (!decision || decision.batch === shownBatch) return;
    shownBatch = decision.batch;
    try {
      // The decision is sent before its batch's run is written as finished.
      const run = await finalRun(decision.batch);
      if (shownBatch !== decision.batch) return;
      const overlay = run.result && run.result.artifacts.find((a) => a.name === "ranked_overlay");
      if (!overlay) return;
      picture.replaceChildren(zonePicture(run, overlay, [], decision.aim === "zone" ? decision.zone : null));
      picture.dataset.batch = run.id;
    } catch (_) {
      // The batch's run was deleted: the decision stands without its picture.
    }
  }

  function render() {
    body.replaceChildren(h("div", { class: "grid" },
      h("div", {}, picture, h("h2", {}, "Alerts"),
        session.alerts.length ? h("ul", { class: "plain", id: "alerts" }, session.alerts.map(alertItem)) : h("p", { class: "muted" }, "None.")),
      h("div", {}, decisionCard(session.decision), h("div", { class: "card" }, facts([
        ["Status", badge(session.status)],
        ["Opened", when(session.created_at)],
        ["Last batch", when(session.last_batch_at)],
        ["Closed", session.closed_at ? `${when(session.closed_at)} (${session.close_reason})` : null],
        ["Batches", String(session.batches)],
        ["Method", session.options.method || "default"],
        ["Preference", session.options.preference || null],
        ["VLM every", `${session.vlm_interval_s} s`],
        ["Labels", Object.keys(session.labels).length ? labels(session.labels) : null],
      ])))));
    showBatch(session.decision);
  }

  const reread = debounced(300, () => getJson(`/v1/sessions/${id}`).then((fresh) => {
    mergeSession(session, fresh);
    render();
  }).catch(() => {}));
  render();
  show(h("h1", {}, `Session ${session.id}`), body, h("h2", {}, "History"), history.el);
  leave = listen((event) => {
    if (event.session !== id) return;
    if (event.type === "decision") {
      placeHistory(history.body, {
        number: event.number,
        run: event.batch,
        status: "succeeded",
        decision: event.decision,
        changed: event.changed,
        amended: event.amended,
        latency_ms: event.latency_ms,
      });
      history.el.querySelector(".empty").hidden = true;
    }
    applySessionEvent(session, event);
    render();
    reread();
  });
}

// ---- start -----------------------------------------------------------------

document.addEventListener("DOMContentLoaded", () => {
  document.getElementById("key-form").addEventListener("submit", keyEntered);
  const forget = document.getElementById("forget-key");
  forget.hidden = !key;
  forget.addEventListener("click", () => {
    sessionStorage.removeItem(KEY_ITEM);
    key = null;
    forget.hidden = true;
    if (socket) socket.close();
    route();
  });
  window.addEventListener("hashchange", route);
  route();
  connect();
});
