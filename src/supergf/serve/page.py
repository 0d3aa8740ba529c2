"""The service's web page: drop or pick photos, see each camera on a top-down plan of the map (its
points and database cameras), with status, confidence and error text, and the recent queries.

One static page; everything it shows comes from GET /map and POST /localize, with the token typed
into the page when the service has one. Server text is set as text, never as HTML."""

PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>supergf visual positioning</title>
<style>
  body { font: 14px system-ui, sans-serif; margin: 0; display: flex; height: 100vh; }
  #side { flex: 0 0 360px; box-sizing: border-box; padding: 12px; overflow-y: auto; border-right: 1px solid #ccc; }
  #plan { flex: 1; min-width: 0; height: 100vh; }
  #drop { border: 2px dashed #888; padding: 18px; text-align: center; margin-bottom: 10px; }
  #drop.over { background: #eef; }
  #queries li { margin: 6px 0; padding: 4px; border-left: 4px solid #999; list-style: none; }
  #queries li[data-status=ok] { border-color: #2a2; }
  #queries li[data-status=rejected] { border-color: #e90; }
  #queries li[data-status=failed], #queries li[data-status=error] { border-color: #d22; }
  #queries { padding: 0; }
  .detail { color: #555; font-size: 12px; }
  #token-row { display: none; margin-bottom: 8px; }
</style>
</head>
<body>
<div id="side">
  <h3>supergf visual positioning</h3>
  <div id="token-row">token <input id="token" type="password"> <button id="token-set">use</button></div>
  <div id="map-info">loading the map...</div>
  <div id="drop">drop photos here, or <input id="files" type="file" accept="image/*" multiple></div>
  <label>session <input id="session" placeholder="optional: one camera's sequence"></label>
  <h4>recent queries</h4>
  <ul id="queries"></ul>
</div>
<canvas id="plan"></canvas>
<script>
"use strict";
const state = { map: null, queries: [], token: sessionStorage.getItem("supergf-token") || "" };
window.supergfQueries = state.queries;
const RECENT = 50;

function headers() { return state.token ? { Authorization: "Bearer " + state.token } : {}; }

async function loadMap() {
  const info = document.getElementById("map-info");
  const answer = await fetch("/map", { headers: headers() });
  if (answer.status === 401) {
    document.getElementById("token-row").style.display = "block";
    info.textContent = "this service needs a token";
    return;
  }
  const body = await answer.json();
  if (!answer.ok) { info.textContent = "map: " + (body.error || answer.status); return; }
  state.map = body;
  info.textContent = `${body.run}: ${body.num_images} database images, ${body.num_points} points`;
  draw();
}

function toPlan(xyz) {
  const a = state.map.plan.axes;
  return [0, 1].map(i => a[i][0] * xyz[0] + a[i][1] * xyz[1] + a[i][2] * xyz[2]);
}

function viewDirection(q) {  // the third row of the world-to-camera rotation of (w, x, y, z)
  const [w, x, y, z] = q;
  return [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)];
}

function frame(canvas) {
  const xy = state.map.plan.points.concat(state.map.plan.cameras.map(c => c.xy));
  const xs = xy.map(p => p[0]), ys = xy.map(p => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const scale = 0.9 * Math.min(canvas.width / Math.max(x1 - x0, 1e-6), canvas.height / Math.max(y1 - y0, 1e-6));
  return p => [canvas.width / 2 + (p[0] - (x0 + x1) / 2) * scale, canvas.height / 2 - (p[1] - (y0 + y1) / 2) * scale];
}

function camera(ctx, at, p, dir, colour, size) {
  const [u, v] = at(p), [du, dv] = [dir[0], dir[1]];
  const n = Math.hypot(du, dv) || 1;
  ctx.strokeStyle = ctx.fillStyle = colour;
  ctx.beginPath(); ctx.arc(u, v, size, 0, 2 * Math.PI); ctx.fill();
  ctx.beginPath(); ctx.moveTo(u, v); ctx.lineTo(u + 4 * size * du / n, v - 4 * size * dv / n); ctx.stroke();
}

function draw() {
  const canvas = document.getElementById("plan");
  canvas.width = canvas.clientWidth; canvas.height = canvas.clientHeight;
  if (!state.map) return;
  const ctx = canvas.getContext("2d"), at = frame(canvas);
  ctx.fillStyle = "#9aa";
  for (const p of state.map.plan.points) { const [u, v] = at(p); ctx.fillRect(u, v, 1.5, 1.5); }
  for (const c of state.map.plan.cameras) camera(ctx, at, c.xy, c.dir, "#36c", 2.5);
  for (const q of state.queries) {
    if (q.status !== "ok") continue;
    camera(ctx, at, toPlan(q.pose.center), toPlan(viewDirection(q.pose.qvec)), "#d22", 6);
  }
}

function show(query) {
  state.queries.unshift(query);
  state.queries.splice(RECENT);
  const list = document.getElementById("queries");
  const item = document.createElement("li");
  item.dataset.status = query.status;
  item.dataset.name = query.name;
  const title = document.createElement("div");
  const detail = document.createElement("div");
  detail.className = "detail";
  if (query.status === "error") {
    title.textContent = `${query.name}: error ${query.code}`;
    detail.textContent = query.error;
  } else {
    title.textContent = `${query.name}: ${query.status}, confidence ${query.confidence.toFixed(2)}, ${query.num_inliers} inliers`;
    const where = query.pose ? "centre " + query.pose.center.map(v => v.toFixed(2)).join(", ") + "; " : "";
    detail.textContent = where + (query.reason || "") + ` (${(1000 * query.time_s.total).toFixed(0)} ms)`;
    if (query.pose) item.dataset.center = JSON.stringify(query.pose.center);
  }
  item.append(title, detail);
  list.prepend(item);
  while (list.children.length > RECENT) list.lastChild.remove();
  draw();
}

async function localize(file) {
  const form = new FormData();
  form.append("image", file);
  form.append("name", file.name);
  const session = document.getElementById("session").value.trim();
  if (session) form.append("session", session);
  try {
    const answer = await fetch("/localize", { method: "POST", body: form, headers: headers() });
    const body = await answer.json();
    show(answer.ok ? body : { name: file.name, status: "error", code: answer.status, error: body.error || String(answer.status) });
  } catch (err) {
    show({ name: file.name, status: "error", code: 0, error: String(err) });
  }
}

async function localizeAll(files) { for (const file of files) await localize(file); }

const drop = document.getElementById("drop");
drop.addEventListener("dragover", e => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", e => { e.preventDefault(); drop.classList.remove("over"); localizeAll([...e.dataTransfer.files]); });
document.getElementById("files").addEventListener("change", e => { localizeAll([...e.target.files]); e.target.value = ""; });
document.getElementById("token-set").addEventListener("click", () => {
  state.token = document.getElementById("token").value;
  sessionStorage.setItem("supergf-token", state.token);
  document.getElementById("token-row").style.display = "none";
  loadMap();
});
window.addEventListener("resize", draw);
loadMap();
</script>
</body>
</html>
"""
