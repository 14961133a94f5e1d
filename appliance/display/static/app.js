// The EasyVis operating-room display: the box's rendered views, live, its 3D poses as numbers,
// the trainee's running score, and its health in one line. Plain JavaScript, no build step.
// The gateway sends each view's newest frame only after this page has drawn the one before
// (the "ack"), so a slow screen shows fewer frames, never older ones.
"use strict";

(() => {
  const params = new URLSearchParams(location.search);
  const wantBox = params.get("box");
  const wantViews = params.get("view") ? params.get("view").split(",").filter(Boolean) : null;
  const single = !!(wantViews && wantViews.length === 1);
  const $ = (id) => document.getElementById(id);

  // A token in the address's fragment (#token=...) is kept for this tab and taken off the address.
  const frag = new URLSearchParams(location.hash.slice(1));
  if (frag.get("token") !== null) {
    sessionStorage.setItem("easyvis-token", frag.get("token"));
    history.replaceState(null, "", location.pathname + location.search);
  }

  const state = {
    ws: null, role: null, box: wantBox, boxes: [], alive: null, aliveSince: 0,
    noSignalMs: 600, operators: false, tiles: new Map(), stats: null, statsAt: 0,
    pose: null, poseAt: 0, session: null, linkDownSince: null, retryMs: 500, errors: [], lastError: null,
    refused: false, pendingToken: null,
  };
  window.easyvis = state;       // for a look from the browser's console (and the tests)
  if (single) document.body.classList.add("single");

  const hhmmss = (t) => new Date(t).toLocaleTimeString("en-GB", { hour12: false });
  const fmt = (x, nd = 1) => (x === null || x === undefined ? "–" : Number(x).toFixed(nd));

  function send(msg) {
    if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(msg));
  }

  function showError(text) {
    state.lastError = text;
    state.errors.push(text);
    if (state.errors.length > 50) state.errors.shift();
    const el = $("error");
    el.textContent = text;
    el.hidden = false;
    clearTimeout(showError.timer);
    showError.timer = setTimeout(() => { el.hidden = true; }, 6000);
  }

  // -- the connection ------------------------------------------------------------------------
  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    const ws = new WebSocket(url);
    ws.binaryType = "arraybuffer";
    state.ws = ws;
    ws.onopen = () => {
      state.retryMs = 500;
      send({ type: "hello", token: sessionStorage.getItem("easyvis-token") || "",
             box: state.box, views: wantViews });
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") onText(JSON.parse(ev.data));
      else onFrame(ev.data);
    };
    ws.onclose = (ev) => {
      state.ws = null;
      if (state.linkDownSince === null) state.linkDownSince = Date.now();
      if (ev.code === 4401) {
        state.refused = true;
        $("role").textContent = "refused";
        showError(ev.reason || "this display needs a token");
      }
      for (const t of state.tiles.values()) t.inFlight = false;
      setTimeout(connect, ev.code === 4401 ? 5000 : state.retryMs);
      state.retryMs = Math.min(2000, state.retryMs * 2);
    };
  }

  function onText(msg) {
    switch (msg.type) {
      case "hello":
        state.linkDownSince = null;
        state.noSignalMs = msg.no_signal_ms;
        state.operators = msg.operators;
        setRole(msg.role);
        setBoxes(msg.boxes);
        state.session = null;      // (re)connected: the gateway sends the box's session, if one runs
        drawSession();
        break;
      case "role":
        if (msg.role === "operator" && state.pendingToken) sessionStorage.setItem("easyvis-token", state.pendingToken);
        setRole(msg.role);
        break;
      case "boxes": setBoxes(msg.boxes); break;
      case "box":
        if (msg.box === state.box) { state.alive = msg.alive; state.aliveSince = msg.since * 1000; }
        break;
      case "views": if (msg.box === state.box) for (const v of msg.views) tile(v); break;
      case "pose": state.pose = msg; state.poseAt = Date.now(); drawPose(); break;
      case "stats": state.stats = msg; state.statsAt = Date.now(); break;
      case "session": if (msg.box === state.box) { state.session = msg; drawSession(); } break;
      case "viewpoint": {
        const t = state.tiles.get(msg.view);
        if (t) t.viewpoint = msg;
        break;
      }
      case "error": showError(msg.error); break;
      case "link": break;
    }
  }

  function setRole(role) {
    state.role = role;
    const el = $("role");
    el.className = "role " + role;
    el.textContent = role === "operator"
      ? "operator: drag to orbit, scroll to zoom, double-click to reset"
      : "viewer: view only";
    $("operator").hidden = role === "operator" || !state.operators;
    $("login").hidden = true;
    for (const t of state.tiles.values()) t.el.classList.toggle("operator", role === "operator");
  }

  function setBoxes(boxes) {
    state.boxes = boxes;
    const nav = $("boxes");
    nav.textContent = "";
    for (const b of boxes) {
      const a = document.createElement("a");
      a.href = "?box=" + encodeURIComponent(b.name);
      a.className = (b.alive ? "alive" : "") + (b.name === state.box ? " current" : "");
      a.dataset.box = b.name;
      a.title = b.alive ? "running" : "not running since " + hhmmss(b.since * 1000);
      const dot = document.createElement("span");
      dot.className = "dot";
      a.append(dot, b.name);
      nav.append(a);
      if (b.name === state.box) { state.alive = b.alive; state.aliveSince = b.since * 1000; }
    }
    if (!state.box) {
      if (boxes.length === 1) {
        watch(boxes[0].name);
      } else {
        const list = $("chooser-list");
        list.textContent = "";
        for (const b of boxes) {
          const li = document.createElement("li");
          const a = document.createElement("a");
          a.href = "?box=" + encodeURIComponent(b.name);
          a.textContent = b.name + (b.alive ? "" : " (not running)");
          li.append(a);
          list.append(li);
        }
        $("chooser").hidden = false;
      }
    }
  }

  function watch(box) {
    state.box = box;
    $("chooser").hidden = true;
    const q = new URLSearchParams(location.search);
    q.set("box", box);
    history.replaceState(null, "", "?" + q.toString());
    send({ type: "watch", box, views: wantViews });
    setBoxes(state.boxes);
  }

  // -- the views -----------------------------------------------------------------------------
  function tile(view) {
    if (wantViews && !wantViews.includes(view)) return null;
    let t = state.tiles.get(view);
    if (t) return t;
    const el = document.createElement("figure");
    el.className = "tile" + (state.role === "operator" ? " operator" : "");
    el.dataset.view = view;
    const canvas = document.createElement("canvas");
    canvas.width = 640; canvas.height = 480;
    const cap = document.createElement("figcaption");
    const ns = document.createElement("div");
    ns.className = "nosignal";
    ns.textContent = "NO SIGNAL: waiting for the first frame";
    el.append(canvas, cap, ns);
    $("grid").append(el);
    t = { view, el, canvas, ctx: canvas.getContext("2d"), cap, ns, frames: 0, lastPaint: 0, lastSeq: -1,
          dropped: 0, gaps: 0, shownAt: [], drawMs: 0, viewpoint: null, bad: 0 };
    state.tiles.set(view, t);
    orbitControls(t);
    return t;
  }

  function onFrame(buf) {
    const n = new DataView(buf).getUint32(0);
    const head = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
    const t0 = performance.now();
    const t = head.box === state.box ? tile(head.view) : null;
    const ack = () => send({ type: "ack", id: head.id, draw_ms: performance.now() - t0 });
    if (!t) { ack(); return; }
    createImageBitmap(new Blob([new Uint8Array(buf, 4 + n)], { type: "image/jpeg" })).then((bmp) => {
      if (t.canvas.width !== bmp.width || t.canvas.height !== bmp.height) {
        t.canvas.width = bmp.width; t.canvas.height = bmp.height;
      }
      t.ctx.drawImage(bmp, 0, 0);
      bmp.close();
      ack();
      const now = Date.now();
      if (t.lastSeq >= 0 && head.seq > t.lastSeq + 1) t.gaps += head.seq - t.lastSeq - 1;
      t.lastSeq = head.seq;
      t.box = head.box;
      t.frames += 1;
      t.lastPaint = now;
      t.dropped = head.dropped;
      t.drawMs = performance.now() - t0;
      t.shownAt.push(now);
      if (!t.ns.hidden) t.ns.hidden = true;
    }, () => { t.bad += 1; ack(); });
  }

  // -- drag to orbit, scroll to zoom (operators; the gateway checks the role again) --------------
  function orbitControls(t) {
    let drag = null, dAz = 0, dEl = 0, zoom = 1, timer = null;
    const flush = () => {
      timer = null;
      if (dAz || dEl) send({ type: "orbit", box: state.box, view: t.view,
                             d_azimuth_deg: dAz, d_elevation_deg: dEl });
      if (zoom !== 1) send({ type: "zoom", box: state.box, view: t.view,
                             factor: Math.min(4, Math.max(0.25, zoom)) });
      dAz = dEl = 0; zoom = 1;
    };
    const later = () => { if (!timer) timer = setTimeout(flush, 33); };
    const c = t.canvas;
    c.addEventListener("pointerdown", (e) => {
      if (state.role !== "operator") return;
      drag = { x: e.clientX, y: e.clientY };
      c.setPointerCapture(e.pointerId);
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag = { x: e.clientX, y: e.clientY };
      dAz = Math.max(-180, Math.min(180, dAz - dx * 0.4));
      dEl = Math.max(-90, Math.min(90, dEl + dy * 0.3));
      later();
    });
    const end = () => { drag = null; };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener("wheel", (e) => {
      if (state.role !== "operator") return;
      e.preventDefault();
      zoom *= Math.exp(Math.max(-500, Math.min(500, e.deltaY)) * 0.001);
      later();
    }, { passive: false });
    c.addEventListener("dblclick", () => {
      if (state.role === "operator") send({ type: "reset", box: state.box, view: t.view });
    });
  }

  // -- numbers a trainee reads, and the health line ------------------------------------------
  function drawPose() {
    const el = $("pose");
    const p = state.pose;
    if (!p || p.box !== state.box) { el.textContent = ""; return; }
    el.textContent = "";
    if (!p.tools.length) {
      el.append(line("no grasper in view"));
    }
    p.tools.forEach((tool, i) => {
      const parts = [`Grasper ${i + 1}: jaws open ${fmt(tool.jaw_opening_deg)}°`,
                     `tip ${fmt(tool.tip_height_mm)} mm above the floor`];
      if (tool.tip_gap_mm !== null) parts.push(`tips ${fmt(tool.tip_gap_mm)} mm apart`);
      const l = line(parts.join(" · ") + (tool.held ? " (held)" : ""));
      l.className = "tool";
      l.dataset.track = tool.track_id;
      l.dataset.jaw = tool.jaw_opening_deg ?? "";
      l.dataset.height = tool.tip_height_mm ?? "";
      el.append(l);
    });
    el.append(line(`${p.beans} bean${p.beans === 1 ? "" : "s"} in view`));
  }

  // the training session: who, what, how long, the beans, each tool's path (session_feed.py)
  function clock(s) {
    if (s === null || s === undefined) return "–";
    const t = Math.floor(s), h = Math.floor(t / 3600), m = Math.floor(t / 60) % 60, sec = t % 60;
    const mm = h ? String(m).padStart(2, "0") : String(m);
    return (h ? h + ":" : "") + mm + ":" + String(sec).padStart(2, "0");
  }

  function drawSession() {
    const el = $("session");
    const s = state.session;
    const who = s ? [s.trainee || "trainee", s.task].filter(Boolean).join(" · ") : "";
    const beans = s ? `placed ${s.beans_placed} · dropped ${s.drops}` + (s.lost ? ` · lost ${s.lost}` : "") : "";
    el.dataset.state = s ? s.state : "none";
    el.classList.toggle("idle", !s || s.state !== "running");
    if (!s || s.state === "none") { el.textContent = "no session"; return; }
    if (s.state === "stopped") {
      el.textContent = `no session · last: ${who} · ${clock(s.elapsed_s)} · ${beans}`;
      return;
    }
    el.textContent = "";
    el.append(line(`Session: ${who} · ${clock(s.elapsed_s)} · ${beans}`));
    const paths = s.tools.map((t) => `${t.tool} ${fmt(t.path_length_mm, 0)} mm`).join(" · ");
    if (paths) el.append(line("path " + paths));
  }

  function line(text) {
    const d = document.createElement("div");
    d.textContent = text;
    return d;
  }

  function tick() {
    const now = Date.now();
    const linkDown = state.linkDownSince !== null;
    for (const t of state.tiles.values()) {
      while (t.shownAt.length && t.shownAt[0] < now - 1000) t.shownAt.shift();
      const stale = linkDown || now - t.lastPaint > state.noSignalMs;
      if (stale) {
        t.ns.hidden = false;
        t.ns.textContent = t.lastPaint ? "NO SIGNAL since " + hhmmss(t.lastPaint)
                                       : "NO SIGNAL: waiting for the first frame";
      }
      let cap = `${t.view} · ${t.shownAt.length} fps`;
      if (t.dropped) cap += ` · ${t.dropped} dropped here`;
      if (t.viewpoint) cap += ` · ${fmt(t.viewpoint.distance_mm, 0)} mm, ${fmt(t.viewpoint.azimuth_deg, 0)}°/` +
                              `${fmt(t.viewpoint.elevation_deg, 0)}°`;
      t.cap.textContent = cap;
    }
    // numbers that stopped coming are not shown as if they were live
    const poseEl = $("pose");
    const poseStale = !!state.poseAt && (linkDown || now - state.poseAt > state.noSignalMs);
    if (poseStale && !poseEl.classList.contains("stale")) {
      poseEl.textContent = "no pose since " + hhmmss(state.poseAt);
    }
    poseEl.classList.toggle("stale", poseStale);
    $("session").classList.toggle("stale", linkDown);
    health(now, linkDown);
  }

  function health(now, linkDown) {
    const el = $("health");
    let text, bad = true;
    if (state.refused && linkDown) text = "refused by the display gateway: " + (state.lastError || "");
    else if (linkDown) text = "NO SIGNAL: the display gateway is unreachable since " + hhmmss(state.linkDownSince) +
                              "; retrying";
    else if (!state.box) text = "no box chosen";
    else if (state.alive === false) {
      text = `${state.box} is not running ` + (state.aliveSince ? `(since ${hhmmss(state.aliveSince)})`
                                                                : "(no alive token seen from it)");
    }
    else if (!state.stats || now - state.statsAt > 2500) {
      text = `${state.box}: no stats` + (state.statsAt ? " since " + hhmmss(state.statsAt) : " yet");
    } else {
      const s = state.stats;
      const miss = Object.entries(s.missing).map(([k, v]) => `${k} (${v})`).join(", ") || "none";
      let shown = 0, dropped = 0;
      for (const t of state.tiles.values()) { shown += t.shownAt.length; dropped += t.dropped; }
      text = `${state.box} · ${fmt(s.fps)} frame sets/s · latency ${fmt(s.latency_ms, 0)} ms ` +
             `(p99 ${fmt(s.latency_p99_ms, 0)}) · missing views: ${miss} · BPE ${fmt(s.bpe_px, 2)} px · ` +
             `degrade L${s.degrade_level} · this screen ${shown} frames/s, ${dropped} dropped`;
      bad = s.degrade_level > 0 || miss !== "none";
    }
    el.textContent = text;
    el.classList.toggle("bad", bad);
  }

  // -- operator login ----------------------------------------------------------------------
  $("operator").addEventListener("click", () => { $("login").hidden = false; $("token").focus(); });
  $("login").addEventListener("submit", (e) => {
    e.preventDefault();
    const token = $("token").value;
    $("token").value = "";
    state.pendingToken = token;       // kept for reconnecting only once the gateway took it
    send({ type: "auth", token });
  });

  for (const v of wantViews || []) tile(v);
  setInterval(tick, 100);
  connect();
})();
