// The room dashboard: draws each state the server sends (at most once per animation frame) and
// records, for every new pose it draws, the pose's send time and the time it was drawn.
"use strict";
const PALETTE = ["#1f78b5", "#ff800d", "#2ca12c", "#d62728", "#9467bd", "#8c564a", "#e377c2", "#808080"];
const view = {
  state: null, updates: 0, draws: 0, drawn: [], seenPose: {}, colours: {}, previews: {}, previewCount: 0,
  lastDrawnPositions: {},
};
window.coplanarView = view;
let pending = false;
const sock = coplanar.connect(onText, onBinary, coplanar.setConn);

function colour(id) {
  if (!(id in view.colours)) view.colours[id] = PALETTE[Object.keys(view.colours).length % PALETTE.length];
  return view.colours[id];
}

function onText(text) {
  const s = JSON.parse(text);
  if (typeof s !== "object" || s === null || !Array.isArray(s.peers)) throw new Error("not a room state");
  view.state = s;
  view.stateAt = coplanar.wallNow();  // when this state reached the page (bench_view splits the latency here)
  view.updates += 1;
  if (!pending) { pending = true; requestAnimationFrame(draw); }
}

function onBinary(buf) {
  const img = coplanar.parseImage(buf);
  if (img.kind !== 1) return;
  view.previewCount += 1;
  const old = view.previews[img.peer];
  view.previews[img.peer] = { url: URL.createObjectURL(img.jpeg), t: img.t, seq: img.seq };
  if (old) URL.revokeObjectURL(old.url);
  drawPreviews();
}

function fmt(v, digits = 1, unit = "") { return (v === null || v === undefined || !isFinite(v)) ? "—" : v.toFixed(digits) + unit; }
function el(tag, attrs = {}, text) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) e.setAttribute(k, v);
  if (text !== undefined) e.textContent = text;
  return e;
}

function draw() {
  pending = false;
  const s = view.state;
  if (!s) return;
  const drawnAt = coplanar.wallNow();
  drawMap(s);
  drawCards(s);
  const doneAt = coplanar.wallNow();
  view.draws += 1;
  // One record per pose drawn for the first time: its sender time and when it reached the screen.
  const fresh = [];
  for (const p of s.peers) {
    if (!p.pose) continue;
    const key = p.id;
    if (view.seenPose[key] !== p.pose.seq) {
      view.seenPose[key] = p.pose.seq;
      fresh.push({ peer: p.id, seq: p.pose.seq, t_pose_ms: p.pose.t * 1000, t_recv_ms: p.pose.recv * 1000,
                   t_snap_ms: s.t * 1000, t_msg_ms: view.stateAt, t_draw_ms: drawnAt, t_done_ms: doneAt });
    }
  }
  if (fresh.length) {
    view.drawn.push(...fresh);
    if (view.drawn.length > 50000) view.drawn.splice(0, view.drawn.length - 50000);
  }
}

function bounds(s) {
  const xs = [], zs = [];
  const add = (x, z) => { if (isFinite(x) && isFinite(z)) { xs.push(x); zs.push(z); } };
  for (const p of s.peers) {
    for (const [x, z] of (p.hull || [])) add(x, z);
    if (p.pose) add(p.pose.x, p.pose.z);
    for (const [x, z] of p.trail) add(x, z);
  }
  if (s.shared_area) for (const [x, z] of s.shared_area.pts) add(x, z);
  if (!xs.length) return { cx: 0, cz: 0, r: 1.5 };
  const minx = Math.min(...xs), maxx = Math.max(...xs), minz = Math.min(...zs), maxz = Math.max(...zs);
  const r = Math.max(maxx - minx, maxz - minz, 1.0) / 2 + 0.4;
  return { cx: (minx + maxx) / 2, cz: (minz + maxz) / 2, r };
}

function drawMap(s) {
  const canvas = document.getElementById("topdown");
  const g = canvas.getContext("2d");
  const W = canvas.width, H = canvas.height;
  g.clearRect(0, 0, W, H);
  const waiting = document.getElementById("waiting");
  const present = s.peers.filter((p) => p.alive);
  waiting.hidden = present.length > 0;
  waiting.textContent = `waiting for peers in room ${s.room}`;
  document.getElementById("title").textContent = `coplanar room ${s.room}`;
  document.getElementById("summary").textContent =
    `${present.length} peer(s) · leader ${s.leader ?? "none"} · ${s.n} seat(s) · ${s.rejected} message(s) rejected here`
    + (coplanar.bad ? ` · ${coplanar.bad} bad update(s) ignored` : "");
  const b = bounds(s);
  const scale = Math.min(W, H) / (2 * b.r);
  const X = (x) => W / 2 + (x - b.cx) * scale;   // x to the right
  const Z = (z) => H / 2 + (z - b.cz) * scale;   // z down the page (seen from +y)
  // a 0.5 m grid
  g.strokeStyle = "#222"; g.lineWidth = 1;
  for (let v = Math.floor((b.cx - b.r) * 2) / 2; v <= b.cx + b.r; v += 0.5) { g.beginPath(); g.moveTo(X(v), 0); g.lineTo(X(v), H); g.stroke(); }
  for (let v = Math.floor((b.cz - b.r) * 2) / 2; v <= b.cz + b.r; v += 0.5) { g.beginPath(); g.moveTo(0, Z(v)); g.lineTo(W, Z(v)); g.stroke(); }
  const poly = (pts) => { g.beginPath(); pts.forEach(([x, z], i) => (i ? g.lineTo(X(x), Z(z)) : g.moveTo(X(x), Z(z)))); g.closePath(); };
  const area = document.getElementById("area");
  if (s.shared_area && s.shared_area.pts.length >= 3) {
    poly(s.shared_area.pts);
    g.fillStyle = "rgba(60, 200, 60, 0.35)"; g.fill();
    g.strokeStyle = "#3ce65a"; g.lineWidth = 3; g.stroke();
    area.textContent = `shared area ${s.shared_area.area.toFixed(3)} m² of ${s.shared_area.members.join(", ")} `
      + `(leader ${s.shared_area.leader}, epoch ${s.shared_area.epoch})`;
    area.dataset.members = s.shared_area.members.join(",");
    area.dataset.area = s.shared_area.area;
  } else {
    area.textContent = "no shared area yet";
    area.dataset.members = ""; area.dataset.area = "0";
  }
  for (const p of s.peers) {
    if (!p.hull || p.hull.length < 3) continue;
    poly(p.hull);
    g.strokeStyle = colour(p.id); g.lineWidth = 2; g.setLineDash(p.alive ? [] : [6, 4]); g.stroke(); g.setLineDash([]);
  }
  // seats on a ring around the tables: peer i's table +x axis lands at (cos θ, -sin θ) in P'
  const ring = b.r * 0.92;
  for (const p of s.peers) {
    if (p.seat_theta === null || p.seat_theta === undefined) continue;
    const sx = b.cx + ring * Math.cos(p.seat_theta), sz = b.cz - ring * Math.sin(p.seat_theta);
    g.beginPath(); g.arc(X(sx), Z(sz), 9, 0, 2 * Math.PI);
    g.strokeStyle = colour(p.id); g.lineWidth = 2; g.stroke();
    g.fillStyle = "#ddd"; g.font = "11px sans-serif"; g.fillText(`seat ${p.seat}`, X(sx) + 12, Z(sz) + 4);
  }
  const list = document.getElementById("avatars");
  const items = new Map([...list.children].map((e) => [e.dataset.peer, e]));
  let at = 0;  // the list is kept in the state's order, its items reused (no new nodes per frame)
  for (const p of s.peers) {
    const c = colour(p.id);
    if (p.trail.length > 1) {
      g.beginPath(); p.trail.forEach(([x, z], i) => (i ? g.lineTo(X(x), Z(z)) : g.moveTo(X(x), Z(z))));
      g.strokeStyle = c; g.globalAlpha = 0.5; g.lineWidth = 2; g.stroke(); g.globalAlpha = 1;
    }
    if (!p.pose) continue;
    const px = X(p.pose.x), pz = Z(p.pose.z);
    const hx = Math.cos(p.pose.heading), hz = Math.sin(p.pose.heading);
    g.globalAlpha = p.shown === "ok" ? 1 : 0.4;
    g.beginPath(); g.arc(px, pz, 8, 0, 2 * Math.PI); g.fillStyle = c; g.fill();
    g.beginPath(); g.moveTo(px, pz); g.lineTo(px + 28 * hx, pz + 28 * hz); g.strokeStyle = c; g.lineWidth = 3; g.stroke();
    g.fillStyle = "#fff"; g.font = "bold 13px sans-serif";
    g.fillText((p.leader ? "★ " : "") + p.id, px + 11, pz - 10);
    g.globalAlpha = 1;
    let item = items.get(p.id);
    if (!item) item = el("li", { "data-peer": p.id });
    items.delete(p.id);
    item.dataset.x = p.pose.x.toFixed(4); item.dataset.z = p.pose.z.toFixed(4); item.dataset.seq = p.pose.seq;
    item.textContent = `${p.leader ? "★ " : ""}${p.id}: (${p.pose.x.toFixed(2)}, ${p.pose.z.toFixed(2)}) m, heading `
      + `${(p.pose.heading * 180 / Math.PI).toFixed(0)}°`;
    item.style.color = c;
    if (list.children[at] !== item) list.insertBefore(item, list.children[at] || null);
    at += 1;
  }
  for (const gone of items.values()) gone.remove();
}

const cardSaid = new WeakMap();  // card element -> what it shows now

function drawCards(s) {
  const box = document.getElementById("cards");
  const keep = new Set();
  for (const p of s.peers) {
    keep.add(p.id);
    let card = box.querySelector(`[data-peer="${CSS.escape(p.id)}"]`);
    if (!card) { card = el("article", { class: "card", "data-peer": p.id }); box.appendChild(card); }
    const metric = p.scaled === null ? "—" : p.scaled ? `yes (scale ${fmt(p.scale, 3)})` : "no";
    const rows = [
      ["state", p.shown + (p.why_lost ? "" : "")],
      ["fps", fmt(p.fps)],
      ["metric", metric],
      ["why", p.reason ? `${p.reason}${p.detail ? ": " + p.detail : ""}` : "—"],
      ["latency", `p50 ${fmt(p.latency_ms.p50)} / p99 ${fmt(p.latency_ms.p99)} ms (${p.latency_ms.n})`],
      ["interval", `p50 ${fmt(p.interval_ms.p50)} / p99 ${fmt(p.interval_ms.p99)} ms`],
      ["rejected", `${p.rejected_by_peer ?? "—"} by the peer, ${p.rejected_here} here`],
      ["seat", p.seat === null ? "—" : `${p.seat} of ${s.n}`],
      ["leader", p.believes_leader ?? "—"],
    ];
    // A card is rebuilt only when what it says changed (its numbers change about twice a second,
    // the map at every pose): rebuilding every card at every frame had been most of the drawing.
    const heading = (p.leader ? "★ " : "") + p.id + (p.leader ? " (leader)" : "");
    const said = JSON.stringify([heading, p.why_lost, rows]);
    if (cardSaid.get(card) === said) continue;
    cardSaid.set(card, said);
    card.className = `card ${p.shown}`;
    card.dataset.shown = p.shown;
    card.style.borderLeftColor = colour(p.id);
    card.replaceChildren();
    card.appendChild(el("h2", {}, heading));
    if (p.why_lost) card.appendChild(el("p", { class: "why" }, `lost: ${p.why_lost}`));
    const dl = el("dl");
    for (const [k, v] of rows) { dl.appendChild(el("dt", {}, k)); dl.appendChild(el("dd", { "data-k": k }, v)); }
    card.appendChild(dl);
  }
  for (const card of [...box.children]) if (!keep.has(card.dataset.peer)) card.remove();
}

function drawPreviews() {
  const box = document.getElementById("previews");
  for (const [peer, p] of Object.entries(view.previews)) {
    let fig = box.querySelector(`[data-peer="${CSS.escape(peer)}"]`);
    if (!fig) {
      fig = el("figure", { "data-peer": peer });
      fig.appendChild(el("img", { alt: `${peer}'s AR view` }));
      fig.appendChild(el("figcaption"));
      box.appendChild(fig);
    }
    fig.querySelector("img").src = p.url;
    fig.querySelector("figcaption").textContent = `${peer} · preview ${p.seq}`;
  }
}

// Reports go back to the server too (bench and logs read them there when no driver is attached).
setInterval(() => {
  if (view.drawn.length) sock.send({ kind: "drawn", n: view.drawn.length, updates: view.updates, bad: coplanar.bad });
}, 5000);
