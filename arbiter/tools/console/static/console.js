// flipteam console: the page. One WebSocket to the console process; the charts are uPlot's.
// What the person does is sent as {"type":"input","hold":bool,"u":number} at every change and
// every 50 ms: the heartbeat by which the console tells a live page from a frozen one.
"use strict";
(() => {
  const WINDOW = 300;          // points kept per chart: 30 s at 10 Hz
  const HEARTBEAT_MS = 50;
  const $ = (id) => document.getElementById(id);
  const st = { vehicle: null, role: "-", uLimit: 20, target: 0, hold: false, u: 0, authority: "-", decision: null,
    fleet: null, shown: null, roster: -1 };  // the last "fleet" message (its rows in the console's triage order,
  // triage.py) and the one the fleet view shows (rendered once per animation frame, the latest)

  // ---------------------------------------------------------------- charts
  const stepped = uPlot.paths.stepped({ align: 1 });
  function chart(el, title, series, scales) {
    const opts = { title, width: Math.max(400, el.parentElement.clientWidth - 20), height: 170,
      scales: Object.assign({ x: { time: true } }, scales || {}),
      series: [{}].concat(series), legend: { live: false } };
    const data = [[]].concat(series.map(() => []));
    return { plot: new uPlot(opts, data, el), data, dirty: false };
  }
  const charts = {
    altitude: chart($("chart-altitude"), "altitude (m) against the target",
      [{ label: "altitude", stroke: "#26c", width: 2 }, { label: "target", stroke: "#999", dash: [5, 5], points: { show: false } }]),
    setpoint: chart($("chart-setpoint"), "setpoint applied (m/s²), by whom",
      [{ label: "by the person (H)", stroke: "#e60", width: 2, paths: stepped },
       { label: "by autonomy (A)", stroke: "#26c", width: 2, paths: stepped }]),
    authority: chart($("chart-authority"), "authority per step (1 = H, 0 = A); failsafes, releases",
      [{ label: "authority", stroke: "#283", width: 2, paths: stepped },
       { label: "failsafe", stroke: "#c00", paths: () => null, points: { show: true, size: 10, fill: "#c00" } },
       { label: "release", stroke: "#e60", paths: () => null, points: { show: true, size: 8, fill: "#e60" } }],
      { y: { range: [-0.2, 1.2] } }),
    phat: chart($("chart-phat"), "p̂ with the band [p_lower, p_upper]",
      [{ label: "p_hat", stroke: "#93c", width: 2 }, { label: "p_lower", stroke: "#c33", dash: [4, 4] },
       { label: "p_upper", stroke: "#283", dash: [4, 4] }], { y: { range: [0, 1] } }),
  };
  const lag = window.flipteamLag = [];  // s from the arbiter's stamp of a state to its handling here
  let clock = null;  // playback: the recorded time of the message being shown; live: null (now)
  function add(c, values) {
    const t = clock !== null ? clock : Date.now() / 1000;
    c.data[0].push(t);
    values.forEach((v, i) => c.data[i + 1].push(v === undefined ? null : v));
    if (c.data[0].length > WINDOW) c.data.forEach((a) => a.shift());
    c.dirty = true;
  }
  function draw() {   // once per frame, whatever the message rate: the page keeps up
    for (const c of Object.values(charts)) if (c.dirty) { c.plot.setData(c.data); c.dirty = false; }
    requestAnimationFrame(draw);
  }
  requestAnimationFrame(draw);

  // ---------------------------------------------------------------- the socket
  let ws = null;
  function send(msg) { if (ws && ws.readyState === 1) ws.send(JSON.stringify(msg)); }
  let lastInput = 0;
  function sendInput() {
    if (st.role !== "pilot") return;
    lastInput = Date.now();
    send({ type: "input", hold: st.hold, u: st.u });
  }
  function connect() {
    const q = new URLSearchParams(location.search).get("vehicle");
    ws = new WebSocket(`ws://${location.host}/ws` + (q ? `?vehicle=${encodeURIComponent(q)}` : ""));
    ws.onopen = () => { $("link").textContent = "connected"; $("link").className = "ok"; };
    ws.onclose = () => {
      $("link").textContent = "disconnected: reload to reconnect"; $("link").className = "bad";
      setRole("disconnected", "");
    };
    ws.onmessage = (ev) => {
      // The heartbeat rides on the messages too: a fleet's flood of them (200 a second for 20
      // vehicles) can hold back the 50 ms timer on a busy host, and a page that reads is alive.
      if (Date.now() - lastInput >= HEARTBEAT_MS) sendInput();
      const m = JSON.parse(ev.data);
      if (m.vehicle !== undefined && m.type !== "hello" && m.vehicle !== st.vehicle) return;  // in flight before a turn
      dispatch(m);
    };
  }
  setInterval(sendInput, HEARTBEAT_MS);

  function clearViews() {
    for (const c of Object.values(charts)) { c.data.forEach((a) => { a.length = 0; }); c.dirty = true; }
    $("episodes").tBodies[0].innerHTML = ""; $("alerts").innerHTML = "";
    for (const id of ["altitude", "authority", "step", "episode", "applied", "answer"]) $(id).textContent = "-";
  }
  // The fleet's selector: the page turns to another vehicle (and lets go of this one).
  function turnTo(vehicle) { setHold(false); send({ type: "select", vehicle }); }
  $("vehicles").addEventListener("change", (e) => turnTo(e.target.value));

  // ---------------------------------------------------------------- the fleet view
  // The rows come ranked by the console (triage.py's rank, the one place the order is computed):
  // shown in the order received, never sorted here.
  const dash = "\u2014";
  function ago(now, t) { return `${Math.max(0, now - t).toFixed(1)} s`; }
  // One <tr> per vehicle, made once and updated in place (only what changed is written, and the
  // rows are moved only when the order changed), at most once per animation frame: at 10 Hz per
  // vehicle a fleet of 20 is 200 messages a second, and the page's heartbeat must not wait.
  const fleetRows = new Map();
  const CELLS = ["key", "vehicle", "authority", "attention", "calling", "since", "person"];
  function set(o, k, v) { if (o[k] !== v) o[k] = v; }
  function fleetRow(vehicle) {
    let tr = fleetRows.get(vehicle);
    if (!tr) {
      tr = document.createElement("tr");
      for (const name of CELLS) tr.insertCell().className = name;
      tr.addEventListener("click", () => { if (vehicle !== st.vehicle) turnTo(vehicle); });
      fleetRows.set(vehicle, tr);
    }
    return tr;
  }
  let fleetFrame = false;
  function renderSoon() {   // once per frame, the latest message: 200 a second for a fleet of 20
    if (fleetFrame) return;
    fleetFrame = true;
    requestAnimationFrame(() => { fleetFrame = false; renderFleet(); });
  }
  function renderFleet() {
    const m = st.fleet;
    if (!m) return;
    st.shown = m;
    const body = $("fleet").tBodies[0];
    const trs = m.rows.map((r, i) => {
      const tr = fleetRow(r.vehicle), d = tr.dataset;
      set(d, "vehicle", r.vehicle); set(d, "rank", String(i + 1));
      set(d, "episode", r.episode === null ? "" : String(r.episode)); set(d, "k", r.k === null ? "" : String(r.k));
      set(d, "attention", r.attention === null ? "" : String(r.attention));
      set(d, "calling", r.calling ? "1" : "0"); set(d, "silent", r.silent ? "1" : "0");
      set(d, "gone", r.gone ? "1" : "0");
      set(tr, "className", (r.vehicle === st.vehicle ? "here " : "") + (r.calling ? "calling" : ""));
      const auth = r.authority === null ? "-" : r.authority + (r.pilot ? " (pilot)" : "");
      const since = r.since === null ? "" : (r.pending !== null ? `#${r.pending}, ` : "") + ago(m.now, r.since);
      const cells = [i < 9 ? String(i + 1) : "", r.vehicle, auth,
        r.attention === null ? dash : r.attention.toFixed(2), r.calling ? "CALLING" : (r.gone ? "gone" : (r.silent ? "silent" : "")),
        since, r.person === null ? dash : r.person];
      cells.forEach((c, j) => set(tr.cells[j], "textContent", c));
      return tr;
    });
    if (trs.length !== body.rows.length || trs.some((tr, i) => body.rows[i] !== tr)) body.replaceChildren(...trs);
    const p = m.person, el = $("pending");
    set($("person"), "textContent", p === null ? "not heard" : `${p.person} ${p.activity}` +
      (p.holding ? ` ${p.holding}` : "") + (p.switch_to ? ` to ${p.switch_to}` : "") +
      (p.attending && !p.holding ? `, attending ${p.attending}` : ""));
    const pending = p === null ? [] : p.pending;
    set(el.dataset, "vehicles", pending.map((q) => q.vehicle).join(","));
    set(el.dataset, "seq", p === null ? "" : String(p.seq)); set(el.dataset, "sender", p === null ? "" : p.sender);
    set(el, "textContent", pending.length ? pending.map((q, i) => `${q.vehicle} (#${i + 1}, ${ago(m.now, q.since)}` +
      (q.value === null ? "" : `, value ${q.value.toFixed(2)}`) + ")").join(", ") : "-");
  }
  // The attention switch: Enter turns to the top-ranked vehicle, 1-9 to that row's.
  function turnToRow(i) {
    const r = st.shown && st.shown.rows[i];  // the row the person sees
    if (r && r.vehicle !== st.vehicle) turnTo(r.vehicle);
  }

  function setRole(role, why) {
    st.role = role;
    const el = $("role");
    el.textContent = role === "pilot" ? "you fly this vehicle" : (why || role);
    el.className = "role " + role;
    $("hold").disabled = role !== "pilot";
    $("u").disabled = role !== "pilot";
    if (role !== "pilot") setHold(false);
  }

  // The selector: the vehicles served (discovery: those seen so far, the gone ones marked), the
  // latest list by its roster number (a hello and a "vehicles" message may cross).
  function roster(m) {
    const sel = $("vehicles"), gone = new Set(m.gone || []), latest = m.roster === undefined || m.roster >= st.roster;
    if (latest && m.roster !== undefined) st.roster = m.roster;
    if (latest && (m.vehicles.length > 1 || m.discover)) {
      if (Array.from(sel.options, (o) => o.value).join() !== m.vehicles.join()) {
        sel.innerHTML = "";
        for (const v of m.vehicles) sel.add(new Option(v, v));
      }
      for (const o of sel.options) { o.dataset.gone = gone.has(o.value) ? "1" : "0"; o.textContent = o.value + (gone.has(o.value) ? " (gone)" : ""); }
    }
    sel.hidden = sel.options.length < 2 && !m.discover; if (st.vehicle !== null) sel.value = st.vehicle;
  }

  function dispatch(m) { (handlers[m.type] || (() => {}))(m); }

  // ---------------------------------------------------------------- playback of a recording
  const pb = { timeline: [], index: -1, timer: null };
  function showUpTo(i) {   // the views as they were at message i: rebuilt from the messages before it
    clearViews();
    const tl = pb.timeline, from = Math.max(0, i - 3000);
    for (let j = 0; j < from; j++) if (tl[j][1].type === "episode") { clock = tl[j][0]; dispatch(tl[j][1]); }
    for (let j = from; j <= i; j++) { clock = tl[j][0]; dispatch(tl[j][1]); }
    pb.index = i;
    tick();
  }
  function tick() {
    const tl = pb.timeline;
    $("timeline").value = pb.index;
    $("clock").textContent = tl.length ? `${(tl[Math.max(pb.index, 0)][0] - tl[0][0]).toFixed(1)} s of ${(tl[tl.length - 1][0] - tl[0][0]).toFixed(1)} s` : "-";
  }
  function play() {
    if (pb.timer !== null) { clearInterval(pb.timer); pb.timer = null; $("play").textContent = "play"; return; }
    $("play").textContent = "pause";
    let t = pb.index >= 0 ? pb.timeline[pb.index][0] : pb.timeline[0][0];
    pb.timer = setInterval(() => {   // the recorded pace: 100 ms of the recording per 100 ms
      t += 0.1;
      const tl = pb.timeline;
      while (pb.index + 1 < tl.length && tl[pb.index + 1][0] <= t) { pb.index++; clock = tl[pb.index][0]; dispatch(tl[pb.index][1]); }
      tick();
      if (pb.index + 1 >= tl.length) play();
    }, 100);
  }
  $("play").addEventListener("click", play);
  $("timeline").addEventListener("input", (e) => showUpTo(parseInt(e.target.value, 10)));

  const handlers = {
    recording(m) {
      pb.timeline = m.timeline;
      $("timeline").max = Math.max(0, m.timeline.length - 1);
      if (m.timeline.length) showUpTo(0);
    },
    hello(m) {
      if (m.vehicle !== st.vehicle) clearViews();
      st.vehicle = m.vehicle;
      $("vehicle").textContent = m.vehicle;
      roster(m);
      $("fleet-view").hidden = (m.vehicles.length < 2 && !m.discover) || m.role === "playback";
      st.uLimit = m.u_limit; st.target = m.target;
      $("target").textContent = m.target.toFixed(1);
      $("u").min = -m.u_limit; $("u").max = m.u_limit;
      $("playback").hidden = m.role !== "playback";
      setRole(m.role, m.why);
      renderFleet();
    },
    vehicles(m) { roster(m); },   // discovery: a vehicle appeared, went, or is back
    fleet(m) {
      if (st.fleet && m.seq <= st.fleet.seq) return;  // queued from two Zenoh threads: the latest wins
      st.fleet = m;
      renderSoon();
    },
    state(m) {
      const d = m.data, alt = st.target + d.x_hat[0];
      if (clock === null) {  // live: how long after the arbiter stamped it the page shows it (bench.console)
        lag.push(Date.now() / 1000 - d.stamp);
        if (lag.length > 4096) lag.shift();
      }
      st.authority = d.authority;
      $("authority").textContent = d.authority === "H" ? "H (the person)" : "A (autonomy)";
      $("altitude").textContent = alt.toFixed(2);
      $("step").textContent = d.k; $("episode").textContent = d.episode;
      add(charts.altitude, [alt, st.target]);
      add(charts.authority, [d.authority === "H" ? 1 : 0, null, null]);
    },
    decision(m) {
      const d = m.data; st.decision = d;
      const el = $("request");
      let text = `policy ${d.policy}: ${d.regime} at step ${d.k} under ${d.authority}`, toYou = false;
      if (d.authority === "A" && d.regime === "override") { text = "TAKE OVER requested: hold Space to fly"; toYou = true; }
      else if (d.authority === "A" && d.regime === "handoff") { text = "HANDOFF offered to you: hold Space to accept"; toYou = true; }
      else if (d.authority === "H" && d.regime === "handoff") { text = "The policy asks you to HAND BACK: let go of Space"; toYou = true; }
      el.textContent = text; el.className = "request" + (toYou ? " to-you" : "");
      el.dataset.regime = d.regime; el.dataset.toYou = toYou ? "1" : "0";
    },
    applied(m) {
      $("applied").textContent = m.u === null ? `by ${m.by}` : `${m.u.toFixed(2)} by ${m.by}`;
      $("applied").dataset.by = m.by;
      add(charts.setpoint, m.by === "H" ? [m.u, null] : [null, m.u]);
    },
    answer(m) {
      $("answer").textContent = `${m.intent} at step ${m.k}` + (m.u === null ? "" : `, u = ${m.u.toFixed(2)}`);
      if (m.intent === "release") add(charts.authority, [null, null, 0.5]);
    },
    alert(m) {
      const d = m.data, li = document.createElement("li");
      li.textContent = `episode ${d.episode} step ${d.k}: ${d.reason} (p_hat ${d.p_hat.toFixed(2)})`;
      $("alerts").prepend(li);
      if (d.reason.startsWith("failsafe")) { add(charts.authority, [0, 0, null]); }
    },
    diagnostics(m) {
      const f = m.data.fields, body = $("sources").tBodies[0];
      body.innerHTML = "";
      for (const [name, s] of Object.entries(f.sources || {})) {
        const tr = body.insertRow(); tr.insertCell().textContent = name;
        const c = tr.insertCell(); c.textContent = s; c.className = s;
      }
      if (typeof f.p_hat === "number") add(charts.phat, [f.p_hat, f.p_lower, f.p_upper]);
    },
    episode(m) {
      const d = m.data, tr = $("episodes").tBodies[0].insertRow(0);
      const rel = (d.release_steps || []).length;
      [d.episode, d.J.toFixed(2), d.switches, (100 * d.human_fraction).toFixed(0),
       `${d.override_steps.length} / ${d.opportunity_steps.length}`, rel, d.failsafes,
       d.p_hat === null ? "-" : d.p_hat.toFixed(2)].forEach((v) => { tr.insertCell().textContent = v; });
    },
  };

  // ---------------------------------------------------------------- the person's inputs
  function setHold(h) {
    if (h && st.role !== "pilot") return;
    if (st.hold === h) return;
    st.hold = h;
    $("hold").classList.toggle("held", h);
    $("you").textContent = h ? "HOLDING: you want authority" : "not holding";
    sendInput();
  }
  function setU(u) {
    st.u = Math.max(-st.uLimit, Math.min(st.uLimit, Math.round(u * 10) / 10));
    $("u").value = st.u; $("u-value").textContent = st.u.toFixed(1);
    sendInput();
  }
  document.addEventListener("keydown", (e) => {
    if (e.code === "Space") { e.preventDefault(); if (!e.repeat) setHold(true); }
    else if (e.code === "ArrowUp") { e.preventDefault(); setU(st.u + 0.5); }
    else if (e.code === "ArrowDown") { e.preventDefault(); setU(st.u - 0.5); }
    else if (e.key === "Enter" && st.shown) { e.preventDefault(); turnToRow(0); }
    else if (e.key >= "1" && e.key <= "9" && e.key.length === 1 && st.shown) { e.preventDefault(); turnToRow(Number(e.key) - 1); }
  });
  document.addEventListener("keyup", (e) => { if (e.code === "Space") { e.preventDefault(); setHold(false); } });
  // A key held while the page loses focus never sees its keyup: letting go is the safe reading.
  window.addEventListener("blur", () => setHold(false));
  document.addEventListener("visibilitychange", () => { if (document.hidden) setHold(false); });
  const btn = $("hold");
  btn.addEventListener("pointerdown", (e) => { btn.setPointerCapture(e.pointerId); setHold(true); });
  for (const ev of ["pointerup", "pointercancel", "lostpointercapture"]) btn.addEventListener(ev, () => setHold(false));
  $("u").addEventListener("input", (e) => setU(parseFloat(e.target.value)));
  connect();
})();
