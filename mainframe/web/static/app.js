// udssc operator page: draws the map once (/api/map), then the state pushed over /ws.
// SVG user units are metres; #world flips y so map coordinates are used as they are.
"use strict";

const SVG_NS = "http://www.w3.org/2000/svg";
const $ = (id) => document.getElementById(id);
let MAP = null;
let ws = null;
let retryMs = 250;
let lastState = null;

// ---------------------------------------------------------------- token (the address the mainframe printed
// carries it in the fragment, which the browser never sends; the tab keeps it in sessionStorage)

function takeTokenFromUrl() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) {
    sessionStorage.setItem("udssc-token", decodeURIComponent(m[1]));
    history.replaceState(null, "", location.pathname);  // keep it out of the address bar
  }
}
const token = () => sessionStorage.getItem("udssc-token") || "";
function authHeaders() {
  return token() ? { Authorization: "Bearer " + token() } : {};
}
function askToken() {
  $("token-box").hidden = false;
  $("token-input").focus();
}
$("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  sessionStorage.setItem("udssc-token", $("token-input").value);
  $("token-box").hidden = true;
  start();
});

// ---------------------------------------------------------------- drawing helpers

function el(name, attrs, parent) {
  const e = document.createElementNS(SVG_NS, name);
  for (const [k, v] of Object.entries(attrs || {})) e.setAttribute(k, v);
  if (parent) parent.appendChild(e);
  return e;
}
const pts = (list) => list.map(([x, y]) => `${x},${y}`).join(" ");
const fmt = (v, d = 2) => (v === null || v === undefined ? "–" : Number(v).toFixed(d));

function drawMap(map) {
  MAP = map;
  $("city-name").textContent = "— " + map.name;
  const [x0, y0, x1, y1] = map.bounds;
  $("map").setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);
  for (const g of ["roads", "zones", "refs", "cars", "labels"]) $(g).replaceChildren();
  for (const road of map.roads) {
    const [left, right] = road.edges;
    const ring = (p) => "M" + p.map(([x, y]) => `${x},${y}`).join("L") + "Z";
    if (road.closed) {  // a loop: the surface is the area between its two edges (even-odd)
      el("path", { d: ring(left) + ring(right), class: "road-surface", "fill-rule": "evenodd" }, $("roads"));
    } else {
      el("polygon", { points: pts([...left, ...right.slice().reverse()]), class: "road-surface" }, $("roads"));
    }
    for (const edge of road.edges) el(road.closed ? "polygon" : "polyline", { points: pts(edge), class: "road-edge" }, $("roads"));
    for (const lane of road.lanes) el(road.closed ? "polygon" : "polyline", { points: pts(lane), class: "lane" }, $("roads"));
  }
  for (const zone of map.zones) {
    for (const band of zone.bands) {
      el("polygon", { points: pts(band.outline), class: "zone-" + band.kind, "data-zone": zone.id,
                      "data-road": band.road }, $("zones"));
    }
  }
  $("legend").replaceChildren(...Object.entries(map.modes).map(([mode, color]) => {
    const s = document.createElement("span");
    s.textContent = mode;
    s.style.setProperty("--c", color);
    return s;
  }));
}

function carNode(id) {
  let g = $("cars").querySelector(`g.car[data-car="${CSS.escape(id)}"]`);
  if (g) return g;
  const [len, wid] = MAP.car_size_m;
  g = el("g", { class: "car", "data-car": id, id: "car-" + id }, $("cars"));
  el("rect", { class: "body", x: -len / 2, y: -wid / 2, width: len, height: wid, rx: 0.01 }, g);
  el("polygon", { class: "nose", points: `${len / 2 - 0.025},${-wid / 2 + 0.01} ${len / 2},0 ${len / 2 - 0.025},${wid / 2 - 0.01}`,
                  fill: "#fff" }, g);
  el("text", { class: "car-label", "data-car": id, "text-anchor": "middle" }, $("labels"));
  el("circle", { class: "ref", "data-car": id, r: 0.015 }, $("refs"));
  return g;
}

function drawCars(cars) {
  const seen = new Set();
  for (const c of cars) {
    if (c.x === null) continue;
    seen.add(c.id);
    const g = carNode(c.id);
    const color = MAP.modes[c.mode] || "#ccc";
    const deg = (c.yaw * 180) / Math.PI;
    g.setAttribute("transform", `translate(${c.x} ${c.y}) rotate(${deg})`);
    g.dataset.x = c.x;
    g.dataset.y = c.y;
    g.dataset.yaw = c.yaw;
    g.dataset.mode = c.mode;
    g.classList.toggle("invalid", c.valid === false);
    g.querySelector("rect.body").setAttribute("fill", color);
    const label = $("labels").querySelector(`text[data-car="${CSS.escape(c.id)}"]`);
    const q = c.queue_i ? ` (${c.queue_i},${c.queue_j})` : "";
    label.textContent = `${c.id}${q}${c.t_m_s > 0 ? " t_m " + fmt(c.t_m_s) : ""}`;
    const ref = $("refs").querySelector(`circle[data-car="${CSS.escape(c.id)}"]`);
    if (c.ref) {
      ref.setAttribute("cx", c.ref.x);
      ref.setAttribute("cy", c.ref.y);
      ref.setAttribute("fill", color);
      ref.style.display = "";
    } else {
      ref.style.display = "none";
    }
  }
  for (const g of $("cars").querySelectorAll("g.car")) {
    const hide = !seen.has(g.dataset.car);
    g.style.display = hide ? "none" : "";
    const label = $("labels").querySelector(`text[data-car="${CSS.escape(g.dataset.car)}"]`);
    if (label) label.style.display = hide ? "none" : "";
  }
  placeLabels(cars.filter((c) => c.x !== null));
}

// Labels never cover each other nor another car: each goes to the first free place near its car
// (above, below, then further out, then to the sides), with a leader line when it had to move.
function placeLabels(cars) {
  const [len] = MAP.car_size_m;
  const half = len / 2 + 0.01;
  const boxes = cars.map((c) => ({ x0: c.x - half, x1: c.x + half, y0: -c.y - half, y1: -c.y + half, car: c.id }));
  const overlaps = (a, b) => a.x0 < b.x1 && b.x0 < a.x1 && a.y0 < b.y1 && b.y0 < a.y1;
  const order = [...cars].sort((a, b) => (a.queue_i || 99) - (b.queue_i || 99) || (a.id < b.id ? -1 : 1));
  for (const c of order) {
    const label = $("labels").querySelector(`text[data-car="${CSS.escape(c.id)}"]`);
    const lead = leadNode(c.id);
    label.setAttribute("x", c.x);
    label.setAttribute("y", -c.y);
    const bb = label.getBBox();
    const w = bb.width + 0.01, h = bb.height;
    const base = -c.y - bb.y;  // baseline offset of the text within its box
    const candidates = [];
    for (let k = 0; k < 6; k++) {
      candidates.push([0, -half - 0.005 - h - k * h]);   // above, stacked further out
      candidates.push([0, half + 0.005 + k * h]);        // below
    }
    for (let k = 0; k < 3; k++) {
      candidates.push([half + w / 2 + 0.01 + k * w, -h / 2]);  // right
      candidates.push([-half - w / 2 - 0.01 - k * w, -h / 2]); // left
    }
    let chosen = candidates[0], first = true;
    for (const [dx, dy] of candidates) {
      const box = { x0: c.x + dx - w / 2, x1: c.x + dx + w / 2, y0: -c.y + dy, y1: -c.y + dy + h };
      if (!boxes.some((b) => b.car !== c.id && overlaps(box, b)) && !boxes.some((b) => b.car === c.id && b.label && overlaps(box, b))) {
        chosen = [dx, dy];
        break;
      }
      first = false;
    }
    const [dx, dy] = chosen;
    label.setAttribute("x", c.x + dx);
    label.setAttribute("y", -c.y + dy + base);
    boxes.push({ x0: c.x + dx - w / 2, x1: c.x + dx + w / 2, y0: -c.y + dy, y1: -c.y + dy + h, car: c.id + "#label", label: true });
    const moved = !first && chosen !== candidates[0] && chosen !== candidates[1];
    lead.style.display = moved ? "" : "none";
    if (moved) {
      lead.setAttribute("x1", c.x);
      lead.setAttribute("y1", -c.y);
      lead.setAttribute("x2", c.x + dx);
      lead.setAttribute("y2", -c.y + dy + (dy < 0 ? h : 0));
    }
  }
}

function leadNode(id) {
  let l = $("labels").querySelector(`line.label-lead[data-car="${CSS.escape(id)}"]`);
  if (!l) l = el("line", { class: "label-lead", "data-car": id }, $("labels"));
  return l;
}

function cell(tr, text, cls) {
  const td = document.createElement("td");
  td.textContent = text;
  if (cls) td.className = cls;
  tr.appendChild(td);
  return td;
}

function drawFleet(cars) {
  const rows = cars.map((c) => {
    const tr = document.createElement("tr");
    tr.dataset.car = c.id;
    tr.dataset.state = c.state || "";
    cell(tr, c.id);
    cell(tr, c.alive === null ? "?" : c.alive ? "yes" : "no", c.alive === false ? "bad" : c.alive ? "ok" : "");
    cell(tr, c.state || "?", c.state === "fault" ? "bad" : "");
    cell(tr, c.mode);
    cell(tr, c.battery_mv ? fmt(c.battery_mv / 1000) + " V" : "–", c.battery_mv && c.battery_mv < 4800 ? "bad" : "");
    cell(tr, `${c.fw_version || "–"} / ${c.sw_version || "–"}`, "versions");
    cell(tr, c.link_ok === null ? "?" : c.link_ok ? "ok" : "down", c.link_ok === false ? "bad" : "");
    // only errors after the link came up are faults; the handshake's start-up retries are shown apart
    const errs = cell(tr, String(c.link_errors), c.link_errors ? "bad" : "");
    errs.dataset.errors = c.link_errors;
    errs.dataset.startup = c.link_errors_startup || 0;
    if (c.link_errors_startup) {
      const s = document.createElement("span");
      s.className = "startup";
      s.textContent = `+${c.link_errors_startup} at start`;
      s.title = "counted before the car's link first came up (the firmware booting), or before this page opened";
      errs.appendChild(s);
    }
    cell(tr, c.valid === null ? c.source || "–" : c.valid ? "ok" : c.flags.join(",") || "invalid", c.valid === false ? "bad" : "");
    cell(tr, c.stop_reason || "", "reason");
    return tr;
  });
  $("fleet").tBodies[0].replaceChildren(...rows);
  const sel = $("target");
  const have = new Set([...sel.options].map((o) => o.value));
  for (const c of cars) {
    if (!have.has(c.id)) sel.appendChild(new Option(c.id, c.id));
  }
}

function drawQueues(queues) {
  $("queues").replaceChildren(...(queues.length ? queues : []).map((q) => {
    const div = document.createElement("div");
    div.className = "queue";
    div.dataset.zone = q.zone_id;
    const entries = [...q.entries].sort((a, b) => a.i - b.i);
    div.textContent = `${q.zone_id} (seq ${q.seq}): ` +
      (entries.length ? entries.map((e) => `${e.i}. ${e.car_id} j=${e.j}`).join(" · ") : "empty");
    return div;
  }));
  if (!queues.length) $("queues").textContent = "no queue yet";
}

function drawList(id, items, text) {
  $(id).replaceChildren(...items.map((it) => {
    const li = document.createElement("li");
    li.className = it.kind || it.cmd || "";
    li.textContent = text(it);
    return li;
  }));
}

function render(state) {
  lastState = state;
  if (!MAP) return;
  drawCars(state.cars);
  drawFleet(state.cars);
  drawQueues(state.queues);
  drawList("events", state.events, (e) => `t=${fmt(e.t_s)} s ${e.kind} ${e.car_a}–${e.car_b} ${fmt(e.distance_m, 3)} m`);
  drawList("commands", state.commands, (c) => `${c.cmd} → ${c.key.split("/").pop()} (seq ${c.seq}) ${c.reason}`);
  const rej = Object.entries(state.decode.rejected).map(([k, n]) => `${k} ${n}`).join(", ");
  $("decode").textContent = `decoded ${state.decode.ok}` + (rej ? `, rejected: ${rej}` : "");
  const refused = Object.entries(state.refused || {}).map(([k, n]) => `${k} ${n}`).join(", ");
  $("refused").textContent = refused ? `requests refused: ${refused}` : "";
}

// ---------------------------------------------------------------- connection

function setConn(up, text) {
  const c = $("conn");
  c.className = "pill " + (up ? "up" : "down");
  c.dataset.state = up ? "up" : "down";
  c.textContent = text;
}

async function start() {
  try {
    const r = await fetch("/api/map", { headers: authHeaders(), cache: "no-store" });
    if (r.status === 401) return askToken();
    if (!r.ok) throw new Error("map: HTTP " + r.status);
    drawMap(await r.json());
    connect();
  } catch (err) {
    setConn(false, "server unreachable — retrying");
    setTimeout(start, Math.min((retryMs *= 2), 2000));
  }
}

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  // a browser cannot give a WebSocket headers: the token rides as a subprotocol, never in the URL
  ws = new WebSocket(`${proto}//${location.host}/ws`, ["udssc.v1", "bearer." + token()]);
  ws.onopen = () => {
    retryMs = 250;
    setConn(true, "live");
  };
  ws.onmessage = (ev) => render(JSON.parse(ev.data));
  ws.onclose = () => {
    setConn(false, "disconnected — reconnecting…");
    ws = null;
    // the server may have restarted with another map: start over from /api/map
    setTimeout(start, Math.min((retryMs *= 2), 2000));
  };
  ws.onerror = () => ws && ws.close();
}

// ---------------------------------------------------------------- buttons

async function command(cmd) {
  const car = $("target").value;
  $("cmd-result").textContent = `${cmd}…`;
  try {
    const r = await fetch("/api/command", {
      method: "POST",
      headers: { "Content-Type": "application/json", ...authHeaders() },
      body: JSON.stringify({ cmd, car_id: car || null }),
    });
    const body = await r.json();
    $("cmd-result").textContent = r.ok ? `${cmd} sent to ${body.key} (seq ${body.seq})` : `${cmd} failed: ${body.error}`;
    if (r.status === 401) askToken();
  } catch (err) {
    $("cmd-result").textContent = `${cmd} failed: ${err}`;
  }
}
$("btn-estop").addEventListener("click", () => command("estop"));  // one click, no question
$("btn-stop").addEventListener("click", () => command("stop"));
$("btn-start").addEventListener("click", () => {
  const who = $("target").value || "every car";
  if (confirm(`Start ${who}? The cars will drive.`)) command("start");
});

// for tests and the console: where a map point is in the window (CSS pixels, like getBoundingClientRect)
window.udssc = {
  toPage(x, y) {
    const svg = $("map");
    const p = svg.createSVGPoint();
    p.x = x;
    p.y = -y;
    const q = p.matrixTransform(svg.getScreenCTM());
    return [q.x, q.y];
  },
  state: () => lastState,
};

window.addEventListener("hashchange", () => {
  if (!/token=/.test(location.hash)) return;
  takeTokenFromUrl();
  if (ws) ws.close();  // reconnects with the new token
  else start();
});
takeTokenFromUrl();
start();
