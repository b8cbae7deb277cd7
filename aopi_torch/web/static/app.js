// The F3MRP teacher page (aopi-torch). Plain JS, no build step; talks to the JSON API under /api/
// (documented in aopi_torch/web/app.py). World coordinates are metres: the SVG group #world flips y, so
// the ground path's polyline vertices are the execution's (x, y) position samples, one per sample.
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const NS = "http://www.w3.org/2000/svg";
const V_SLOW = 0.6, V_BACK = -0.3, W_TURN = 0.8, V_FULL = 1.0, W_FULL = 1.5;

const S = {
  mode: null, phase: null, version: -1, operators: [],
  exec: null,          // the execution shown (pending advice, or a reviewed record)
  seg: null,           // [start, stop) selected
  op: null, param: null,
  advice: [],          // added advice
  playing: false, t: 0, lastFrame: 0,
  demo: null, demoN: 0, keys: new Set(), cmd: [0, 0],
  records: [], recordIdx: 0, busy: false,
};

async function api(path, body) {
  const opts = { headers: { "X-AOPI-Token": TOKEN } };
  if (body !== undefined) {
    opts.method = "POST";
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const r = await fetch("/api/" + path, opts);
  let data = null;
  try { data = await r.json(); } catch (e) { data = { error: r.statusText }; }
  if (!r.ok) { const err = new Error(data && data.error ? data.error : r.statusText); err.status = r.status; throw err; }
  return data;
}

function setStatus(text) { $("status").textContent = text; }

function el(tag, attrs, parent) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}

// ------------------------------------------------------------------------------------------ drawing
function fitView(points) {
  let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
  for (const [x, y] of points) { x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y); }
  const m = 1.2;
  x0 -= m; x1 += m; y0 -= m; y1 += m;
  $("map").setAttribute("viewBox", `${x0} ${-y1} ${x1 - x0} ${y1 - y0}`);
  S.view = [x0 + 0.3, x1 - 0.3, y0 + 0.3, y1 - 0.3];
  const g = $("grid");
  g.innerHTML = "";
  for (let x = Math.ceil(x0); x <= x1; x++) el("line", { x1: x, y1: y0, x2: x, y2: y1, class: x === 0 ? "axis" : "gridline" }, g);
  for (let y = Math.ceil(y0); y <= y1; y++) el("line", { x1: x0, y1: y, x2: x1, y2: y, class: y === 0 ? "axis" : "gridline" }, g);
}

function poseMarker(g, pose, size, kind) {
  g.innerHTML = "";
  if (!pose) return;
  const [x, y, th] = pose;
  const c = Math.cos(th), s = Math.sin(th), L = size, W = size * 0.55;
  if (kind === "goal") {
    el("circle", { cx: x, cy: y, r: size * 0.35 }, g);
    el("line", { x1: x, y1: y, x2: x + L * c, y2: y + L * s }, g);
    el("polyline", { points: `${x + L * c - 0.12 * c + 0.08 * s},${y + L * s - 0.12 * s - 0.08 * c} ${x + L * c},${y + L * s} ${x + L * c - 0.12 * c - 0.08 * s},${y + L * s - 0.12 * s + 0.08 * c}` }, g);
    return;
  }
  const pts = [[x + L * c, y + L * s], [x - 0.5 * L * c + W * s, y - 0.5 * L * s - W * c], [x - 0.5 * L * c - W * s, y - 0.5 * L * s + W * c]];
  el("polygon", { points: pts.map((p) => p.join(",")).join(" ") }, g);
}

function pointsAttr(pts) { return pts.map((p) => `${p[0]},${p[1]}`).join(" "); }

function drawExecution() {
  const ex = S.exec;
  const pose = ex.pose;
  fitView([...pose, ex.goal, ex.final_pose]);
  $("ground-path").setAttribute("points", pointsAttr(pose));
  $("demo-path").setAttribute("points", "");
  poseMarker($("goal"), ex.goal, 0.45, "goal");
  $("goal-radius").setAttribute("cx", ex.goal[0]);
  $("goal-radius").setAttribute("cy", ex.goal[1]);
  poseMarker($("start"), pose[0], 0.18, "pose");
  poseMarker($("final-pose"), ex.final_pose, 0.22, "pose");
  const tl = $("timeline");
  tl.max = String(pose.length - 1);
  tl.value = "0";
  S.t = 0;
  showSample(0);
  $("result").textContent = `${ex.success ? "success" : "failure"} — final position error ${ex.pos_error_m.toFixed(2)} m, ` +
    `heading error ${ex.heading_error_rad.toFixed(2)} rad (success: < 1.0 m and < π/2); ` +
    `${pose.length} samples, ${(pose.length * ex.dt_s).toFixed(2)} s`;
  drawSelection();
}

function showSample(i) {
  const ex = S.exec;
  if (!ex) return;
  i = Math.max(0, Math.min(ex.pose.length - 1, i));
  poseMarker($("robot"), ex.pose[i], 0.2, "pose");
  $("timeline").value = String(i);
  $("time").textContent = `${ex.time_s[i].toFixed(2)} s`;
}

function drawSelection() {
  const ex = S.exec;
  const seg = S.seg;
  $("segment").setAttribute("points", seg && ex ? pointsAttr(ex.pose.slice(seg[0], seg[1])) : "");
  $("segment").setAttribute("data-start", seg ? String(seg[0]) : "");
  $("segment").setAttribute("data-stop", seg ? String(seg[1]) : "");
  if (seg && seg[1] - seg[0] === 1 && ex) {  // one sample: a degenerate polyline is invisible; repeat the point
    const p = ex.pose[seg[0]];
    $("segment").setAttribute("points", `${p[0]},${p[1]} ${p[0] + 1e-3},${p[1]}`);
  }
  $("selection").textContent = seg ? `segment: samples ${seg[0]}–${seg[1] - 1} (${seg[1] - seg[0]} of ${ex.pose.length})` : "no segment selected";
  const adv = $("advised");
  adv.innerHTML = "";
  if (ex) for (const a of S.advice) el("polyline", { points: pointsAttr(ex.pose.slice(a.start, a.stop)), class: "advised" }, adv);
  for (const b of document.querySelectorAll("#operators button")) b.classList.toggle("selected", b.dataset.name === S.op);
  renderParams();
  renderAdviceList();
  schedulePreview();
}

function renderOperators() {
  const box = $("operators");
  box.innerHTML = "";
  for (const op of S.operators) {
    const b = document.createElement("button");
    b.dataset.testid = "op-" + op.name;
    b.setAttribute("data-testid", "op-" + op.name);
    b.dataset.name = op.name;
    b.innerHTML = `<b>${op.key}</b> ${op.name.replace(/_/g, " ")} <small></small>`;
    b.querySelector("small").textContent = op.summary;
    b.title = op.doc;  // the formula, on hover
    b.onclick = () => pickOperator(op.name);
    box.appendChild(b);
  }
}

function currentOp() { return S.operators.find((o) => o.name === S.op) || null; }

function renderParams() {
  const box = $("params");
  box.innerHTML = "";
  const op = currentOp();
  if (!op) return;
  for (const p of op.params) {
    const b = document.createElement("button");
    b.setAttribute("data-testid", "param-" + p);
    b.textContent = p;
    b.classList.toggle("selected", S.param === p);
    b.onclick = () => { S.param = p; drawSelection(); };
    box.appendChild(b);
  }
}

function pickOperator(name) {
  if (S.mode !== "teach" || S.phase !== "advice") return;
  S.op = name;
  const op = currentOp();
  if (!op.params.includes(S.param)) S.param = null;
  drawSelection();
}

function draft() {
  const op = currentOp();
  if (!S.seg || !op) return null;
  if (op.params.length && !S.param) return null;
  return { operator: op.name, param: op.params.length ? S.param : null, start: S.seg[0], stop: S.seg[1] };
}

function renderAdviceList() {
  const ol = $("advice-list");
  ol.innerHTML = "";
  for (const a of S.advice) {
    const li = document.createElement("li");
    li.textContent = `${a.operator}${a.param ? " (" + a.param + ")" : ""}: samples ${a.start}–${a.stop - 1}`;
    ol.appendChild(li);
  }
  const d = draft();
  if (d) {
    const li = document.createElement("li");
    li.className = "draft";
    li.textContent = `${d.operator}${d.param ? " (" + d.param + ")" : ""}: samples ${d.start}–${d.stop - 1} (not added yet: Submit sends it too)`;
    ol.appendChild(li);
  }
}

let previewTimer = null;
function schedulePreview() {
  clearTimeout(previewTimer);
  $("changed-points").innerHTML = "";
  const d = draft();
  if (!d || S.mode !== "teach") { $("preview").textContent = ""; return; }
  previewTimer = setTimeout(async () => {
    const ex = S.exec;
    try {
      const r = await api("preview", { run: ex.run, exp: ex.exp, goal_idx: ex.goal_idx, advice: d });
      if (S.exec !== ex) return;
      const g = $("changed-points");
      g.innerHTML = "";
      let nChanged = 0;
      r.steps.forEach((step, k) => {
        const p = ex.pose[step];
        if (r.changed[k]) nChanged++;
        el("circle", { cx: p[0], cy: p[1], r: 0.035, class: r.changed[k] ? "changed" : "unchanged" }, g);
      });
      $("preview").textContent = `${r.steps.length} point(s) will join D, ${nChanged} with a changed value (red)`;
    } catch (e) { $("preview").textContent = "preview: " + e.message; }
  }, 80);
}

// ------------------------------------------------------------------------------- selecting by drag
function toWorld(evt) {
  const path = $("ground-path");
  const m = path.getScreenCTM().inverse();
  const p = new DOMPoint(evt.clientX, evt.clientY).matrixTransform(m);
  return [p.x, p.y];
}

function nearestSample(evt) {
  const ex = S.exec;
  if (!ex) return null;
  const [x, y] = toWorld(evt);
  let best = -1, bd = Infinity;
  ex.pose.forEach((p, i) => { const d = (p[0] - x) ** 2 + (p[1] - y) ** 2; if (d < bd) { bd = d; best = i; } });
  // within ~30 screen pixels of the path
  const ctm = $("ground-path").getScreenCTM();
  const pxPerM = Math.hypot(ctm.a, ctm.b);
  return Math.sqrt(bd) * pxPerM <= 30 ? best : null;
}

let dragFrom = null;
function onDown(evt) {
  if (S.mode !== "teach" || S.phase !== "advice" || !S.exec) return;
  const i = nearestSample(evt);
  if (i === null) return;
  dragFrom = i;
  S.seg = [i, i + 1];
  $("map").setPointerCapture(evt.pointerId);
  drawSelection();
  evt.preventDefault();
}
function onMove(evt) {
  if (dragFrom === null) return;
  const i = nearestSample(evt);
  if (i === null) return;
  S.seg = [Math.min(dragFrom, i), Math.max(dragFrom, i) + 1];
  drawSelection();
}
function onUp() { dragFrom = null; }

// ------------------------------------------------------------------------------------ playback
function togglePlay() {
  if (!S.exec) return;
  S.playing = !S.playing;
  $("play").textContent = S.playing ? "❚❚ pause" : "▶ play";
  if (S.playing) {
    const i = Number($("timeline").value);
    if (i >= S.exec.pose.length - 1) showSample(0);
    S.t = S.exec.time_s[Number($("timeline").value)];
    S.lastFrame = performance.now();
    requestAnimationFrame(frame);
  }
}
function frame(now) {
  if (!S.playing || !S.exec) return;
  S.t += (now - S.lastFrame) / 1000;  // true speed: wall seconds = recorded seconds
  S.lastFrame = now;
  const ts = S.exec.time_s;
  let i = Number($("timeline").value);
  while (i + 1 < ts.length && ts[i + 1] <= S.t) i++;
  showSample(i);
  if (i >= ts.length - 1) { S.playing = false; $("play").textContent = "▶ play"; return; }
  requestAnimationFrame(frame);
}

// ---------------------------------------------------------------------------------- advice actions
function resetAdvice() { S.seg = null; S.op = null; S.param = null; S.advice = []; }

function addDraft() {
  const d = draft();
  if (!d) { setStatus("select a segment and an operator (and its parameter) first"); return false; }
  S.advice.push(d);
  S.seg = null; S.op = null; S.param = null;
  drawSelection();
  return true;
}

function undo() {
  if (S.seg || S.op) { S.seg = null; S.op = null; S.param = null; }
  else S.advice.pop();
  drawSelection();
}

async function send(list) {
  if (S.busy || !S.exec) return;
  S.busy = true;
  const ex = S.exec;
  try {
    await api("advice", { run: ex.run, exp: ex.exp, goal_idx: ex.goal_idx, advice: list });
    setStatus(`run ${ex.run}: ${list.length ? list.length + " advice sent" : "no advice"} — re-deriving the policy…`);
    S.phase = "working";
    schedulePoll(20);
    resetAdvice();
    drawSelection();
    setButtons();
  } catch (e) {
    setStatus("refused: " + e.message);
  } finally { S.busy = false; }
}

function submit() {
  if (S.phase !== "advice") return;
  const list = S.advice.slice();
  const d = draft();
  if (d) list.push(d);
  if (!list.length) { setStatus("nothing to submit: select a segment and an operator, or press No advice"); return; }
  send(list);
}

function setButtons() {
  const advising = S.mode === "teach" && S.phase === "advice";
  for (const id of ["add", "undo", "no-advice", "submit"]) $(id).disabled = !advising;
  $("advice-ui").hidden = S.mode !== "teach" || S.phase === "demo" || S.phase === "live";
  $("demo-ui").hidden = S.phase !== "demo";
  $("live-ui").hidden = S.phase !== "live";
  $("review-ui").hidden = S.mode !== "review";
}

// ------------------------------------------------------------------------------------------ teleop
function commandFromInput() {
  let v = 0, w = 0;
  const full = S.keys.has("Shift");
  if (S.keys.has("ArrowUp")) v += full ? V_FULL : V_SLOW;
  if (S.keys.has("ArrowDown")) v += V_BACK;
  if (S.keys.has("ArrowLeft")) w += full ? W_FULL : W_TURN;
  if (S.keys.has("ArrowRight")) w -= full ? W_FULL : W_TURN;
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  for (const pad of pads) {
    if (!pad) continue;
    const ax = pad.axes;
    if (Math.abs(ax[1]) > 0.1) v = -ax[1] * (ax[1] < 0 ? V_FULL : -V_BACK);
    if (Math.abs(ax[0]) > 0.1) w = -ax[0] * W_FULL;
    break;
  }
  return [v, w];
}

let teleopTimer = null, demoPoll = null;
function startDemo() {
  S.demo = null; S.demoN = 0; S.exec = null; S.seg = null;
  $("ground-path").setAttribute("points", "");
  $("segment").setAttribute("points", "");
  $("changed-points").innerHTML = "";
  $("advised").innerHTML = "";
  $("final-pose").innerHTML = "";
  $("result").textContent = "";
  clearInterval(teleopTimer); clearInterval(demoPoll);
  teleopTimer = setInterval(sendCommand, 50);
  demoPoll = setInterval(pollDemo, 50);
  pollDemo();
}
function stopDemo() { clearInterval(teleopTimer); clearInterval(demoPoll); teleopTimer = demoPoll = null; }

let sending = false;
async function sendCommand() {
  if ((S.phase !== "demo" && S.phase !== "live") || sending) return;
  const [v, w] = commandFromInput();
  S.cmd = [v, w];
  $("command").textContent = `v ${v.toFixed(2)} m/s, ω ${w.toFixed(2)} rad/s`;
  $("live-command").textContent = $("command").textContent;
  sending = true;
  try { await api("teleop", { v, w }); } catch (e) { /* the demonstration may just have ended */ }
  finally { sending = false; }
}

let polling = false;
async function pollDemo() {
  if (polling) return;
  polling = true;
  try {
    const live = S.phase === "live";
    const d = await api((live ? "live" : "demo") + "?since=" + S.demoN);
    if (!S.demo || S.demo.id !== d.id) {
      S.demo = { id: d.id, goal: d.goal, start: d.start, path: [] };
      S.demoN = 0;
      const pts = [d.goal, d.start || [0, 0, 0]];
      fitView([...pts, [0, 0]]);
      poseMarker($("goal"), d.goal, 0.45, "goal");
      $("goal-radius").setAttribute("cx", d.goal[0]);
      $("goal-radius").setAttribute("cy", d.goal[1]);
      if (d.start) poseMarker($("start"), d.start, 0.18, "pose");
      $("demo-path").setAttribute("points", "");
      if (d.since !== 0) { polling = false; return; }
    }
    if (d.start && !S.demo.start) { S.demo.start = d.start; poseMarker($("start"), d.start, 0.18, "pose"); }
    for (const s of d.samples) S.demo.path.push([s[1], s[2], s[3]]);
    S.demoN = d.since + d.samples.length;
    if (d.samples.length) {
      const p = S.demo.path;
      const q = p[p.length - 1], v = S.view;
      if (v && (q[0] < v[0] || q[0] > v[1] || q[1] < v[2] || q[1] > v[3])) fitView([...p, S.demo.goal, [0, 0]]);
      $("demo-path").setAttribute("points", pointsAttr((S.demo.start ? [S.demo.start] : []).concat(p)));
      poseMarker($("robot"), p[p.length - 1], 0.2, "pose");
      const last = d.samples[d.samples.length - 1];
      $("time").textContent = `${last[0].toFixed(2)} s`;
    }
    if (live) {
      $("takeover").disabled = d.taken;
      setStatus(`run ${d.run}: the learner drives — ${d.taken ? "YOU have taken over at step " + d.taken_at + ": drive to the goal" : "take over (T) if it strays"} — ${S.demoN} steps`);
    } else {
      setStatus(`demonstration ${d.index + 1} of ${d.count} (run ${d.run}): drive to the goal — ${S.demoN} steps, ` +
        `${(S.demoN / 30).toFixed(1)} s`);
    }
  } catch (e) { /* ended between polls */ }
  finally { polling = false; }
}

async function takeOver() {
  try { await api("takeover", {}); $("takeover").disabled = true; } catch (e) { setStatus("refused: " + e.message); }
}

async function demoDone() {
  try { await api("demo/done", {}); setStatus("demonstration done — adding it to D…"); } catch (e) { setStatus("refused: " + e.message); }
}

// --------------------------------------------------------------------------------------- state loop
function describe(st) {
  const s = st.status || {};
  if (s.run !== undefined) $("panel-run").textContent = `${s.run}${s.runs !== undefined ? " / " + s.runs : ""}`;
  if (s.success_rate !== undefined && s.success_rate !== null) $("panel-success").textContent = `${(100 * s.success_rate).toFixed(0)} %`;
  if (s.dataset_size !== undefined) $("panel-dataset").textContent = String(s.dataset_size);
  if (s.experiment) $("panel-experiment").textContent = s.experiment;
}

let pollTimer = null, pollBusy = false;
function schedulePoll(ms) { clearTimeout(pollTimer); pollTimer = setTimeout(poll, ms); }
async function poll() {
  if (pollBusy) { schedulePoll(20); return; }
  pollBusy = true;
  try {
    const st = await api("state");
    S.mode = st.mode;
    describe(st);
    if (st.version !== S.version || st.phase !== S.phase) {
      const was = S.phase;
      S.version = st.version;
      S.phase = st.phase;
      await onPhase(st, was);
    }
  } catch (e) {
    if (S.phase === "finished" || S.phase === "stopped") { pollBusy = false; return; }  // its last word stays
    setStatus(e.status === 401 || e.status === 403 ? "this page needs the address aopi printed (with ?token=…)" : "connection lost: " + e.message);
  }
  pollBusy = false;
  if (S.phase === "finished" || S.phase === "stopped") return;
  schedulePoll(S.phase === "advice" ? 250 : 50);  // quicker while the learner works: the next execution shows at once
}

async function onPhase(st, was) {
  setButtons();
  if (st.phase !== "demo" && st.phase !== "live") stopDemo();
  if (st.mode === "review") return;
  const p = st.pending;
  if (st.phase === "advice") {
    if (!S.exec || S.exec.id !== p.id) {
      S.exec = await api("execution");
      resetAdvice();
      S.playing = false;
      drawExecution();
    }
    setStatus(`run ${S.exec.run}: execution ${S.exec.index + 1} of ${S.exec.count} (${S.exec.experiment}) is waiting for advice`);
  } else if (st.phase === "demo" || st.phase === "live") {
    if (was !== st.phase || !S.demo || (p && S.demo.id !== p.id)) startDemo();
  } else if (st.phase === "working") {
    if (was === "demo") setStatus("demonstration recorded — re-deriving the policy…");
    else if (was !== "advice") setStatus((st.status && st.status.message) || "the learner is working…");
  } else if (st.phase === "starting") {
    setStatus((st.status && st.status.message) || "starting: demonstrations and the first policy…");
  } else if (st.phase === "finished") {
    setStatus((st.status && st.status.message) || "finished");
  } else if (st.phase === "stopped") {
    setStatus("the session was stopped (resume it with aopi teach … --resume)");
  }
}

// --------------------------------------------------------------------------------------- review
async function loadReview() {
  S.records = await api("review");
  const sel = $("records");
  sel.innerHTML = "";
  S.records.forEach((r, i) => {
    const o = document.createElement("option");
    o.value = String(i);
    o.textContent = r.kind === "execution"
      ? `run ${r.run} ${r.experiment} — ${r.success ? "success" : "failure"}, ${r.advice} advice (${r.teacher})`
      : `run ${r.run} demonstration (${r.teacher})`;
    sel.appendChild(o);
  });
  sel.onchange = () => showRecord(Number(sel.value));
  if (S.records.length) showRecord(0);
  else setStatus("this session has no recorded executions");
}

async function showRecord(i) {
  if (i < 0 || i >= S.records.length) return;
  S.recordIdx = i;
  $("records").value = String(i);
  const r = await api("review/" + i);
  S.exec = r;
  S.seg = null;
  S.advice = r.advice || [];
  drawExecution();
  const ol = $("review-advice");
  ol.innerHTML = "";
  for (const a of S.advice) {
    const li = document.createElement("li");
    li.textContent = `${a.operator}${a.param ? " (" + a.param + ")" : ""}: samples ${a.start}–${a.stop - 1}`;
    ol.appendChild(li);
  }
  setStatus(`review: record ${i + 1} of ${S.records.length} — ${r.kind} of run ${r.run} (${r.teacher || "?"}), ` +
    `${S.advice.length} advice`);
}

// ------------------------------------------------------------------------------------------ wiring
document.addEventListener("keydown", (evt) => {
  if (evt.key.startsWith("Arrow") || evt.key === "Shift") {
    if (S.phase === "demo" || S.phase === "live") { S.keys.add(evt.key); evt.preventDefault(); return; }
  }
  if ((evt.key === "t" || evt.key === "T") && S.phase === "live") { takeOver(); return; }
  if (evt.target && evt.target.tagName === "SELECT") return;
  if (evt.key === " ") { togglePlay(); evt.preventDefault(); return; }
  if (S.mode === "review") {
    if (evt.key === "ArrowRight" || evt.key === "n") showRecord(S.recordIdx + 1);
    if (evt.key === "ArrowLeft" || evt.key === "p") showRecord(S.recordIdx - 1);
    return;
  }
  if (evt.key === "Enter" && S.phase === "advice") { submit(); evt.preventDefault(); return; }
  if (/^[1-9]$/.test(evt.key) && S.phase === "advice") {
    const op = S.operators[Number(evt.key) - 1];
    if (op) pickOperator(op.name);
  }
});
document.addEventListener("keyup", (evt) => { S.keys.delete(evt.key); });
window.addEventListener("blur", () => S.keys.clear());

$("map").addEventListener("pointerdown", onDown);
$("map").addEventListener("pointermove", onMove);
$("map").addEventListener("pointerup", onUp);
$("map").addEventListener("pointercancel", onUp);
$("timeline").addEventListener("input", () => { S.playing = false; $("play").textContent = "▶ play"; showSample(Number($("timeline").value)); });
$("play").onclick = togglePlay;
$("add").onclick = addDraft;
$("undo").onclick = undo;
$("no-advice").onclick = () => { if (S.phase === "advice") send([]); };
$("submit").onclick = submit;
$("demo-done").onclick = demoDone;
$("takeover").onclick = takeOver;
$("prev").onclick = () => showRecord(S.recordIdx - 1);
$("next").onclick = () => showRecord(S.recordIdx + 1);

(async function init() {
  if (!TOKEN) { setStatus("this page needs the address aopi printed (with ?token=…)"); return; }
  try {
    S.operators = await api("operators");
    renderOperators();
    const st = await api("state");
    S.mode = st.mode;
    setButtons();
    if (st.mode === "review") { $("advice-ui").hidden = true; await loadReview(); return; }
  } catch (e) { setStatus("cannot reach the session: " + e.message); return; }
  poll();
})();
