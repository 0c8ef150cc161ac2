// hitl_app replay page (hitl_app/gui/replay_view.py): the participant's scene in a frame (the
// live page's scene, driven by the server's player), the console's plots around the tick
// shown, the readout of that tick, the timeline and the events. The data is /replay.json;
// the player's state comes on /ws ({type: "state", i, k, t, playing, speed, readout}); the
// page sends play, pause, toggle, speed {value}, seek {t} | {tick}, step {n}.
(function () {
  "use strict";
  const WINDOW_BEFORE_S = 20, WINDOW_AFTER_S = 10; // the plots' window around the tick
  const el = (id) => document.getElementById(id);
  let D = null; // /replay.json
  let S = null; // the last state
  let ws = null;
  let retryMs = 500;

  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
  }
  function fail(text) {
    el("err").style.display = "block";
    el("err").textContent = text;
  }
  const fmt = (v, d = 3) => (v === null || v === undefined ? "\u2013" : Number(v).toFixed(d));
  const sgn = (v, d = 3) => (v === null || v === undefined ? "\u2013" : (v > 0 ? "+" : "") + Number(v).toFixed(d));
  const vec = (a, d = 2) => (a ? "[" + a.map((v) => fmt(v, d)).join(", ") + "]" : "\u2013");
  const esc = (t) => String(t).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
  function side(d) { return d === null ? "" : d > 0 ? " left" : d < 0 ? " right" : ""; }

  // ------------------------------------------------------------------ canvases
  function fit(canvas) {
    const r = canvas.getBoundingClientRect();
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(r.width * dpr)), h = Math.max(1, Math.round(r.height * dpr));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    return [ctx, r.width, r.height];
  }
  const LEVEL_COL = { warning: "#d46a00", error: "#b3001b", fatal: "#b3001b" };
  function eventColour(e) {
    if (e.kind === "design") return "#1746d1";
    if (e.kind === "estimate") return "#0a8a3a";
    if (e.kind === "off road") return "#d46a00";
    return LEVEL_COL[e.level_name] || "#666";
  }

  // the timeline: the whole session; d_m, off-road spans (red), gaps (hatched), events
  // (marks on top), the tick shown (the dark line)
  function drawTimeline() {
    const [ctx, w, h] = fit(el("timeline"));
    ctx.clearRect(0, 0, w, h);
    const x = (t) => 8 + (w - 16) * (t / D.t_end);
    const top = 12, bot = h - 14;
    ctx.fillStyle = "#fff";
    ctx.fillRect(8, top, w - 16, bot - top);
    ctx.fillStyle = "rgba(200,16,46,.35)";
    for (const [a, b] of D.off_road) ctx.fillRect(x(a), top, Math.max(2, x(b) - x(a)), bot - top);
    ctx.fillStyle = "#9aa3ad";
    for (const [a, b] of D.gaps) ctx.fillRect(x(a), top, Math.max(2, x(b) - x(a)), bot - top);
    // d_m, symmetric about 0
    const t = D.columns.t, d = D.columns.d_m;
    let m = 1e-9;
    for (const v of d) if (v !== null) m = Math.max(m, Math.abs(v));
    const mid = (top + bot) / 2, half = (bot - top) / 2 - 2;
    ctx.strokeStyle = "#ccc"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(8, mid); ctx.lineTo(w - 8, mid); ctx.stroke();
    ctx.strokeStyle = _series("d_m").stroke || "#4c9be8"; ctx.lineWidth = 1;
    ctx.beginPath();
    let pen = false;
    for (let j = 0; j < t.length; j++) {
      if (d[j] === null) { pen = false; continue; }
      const px = x(t[j]), py = mid - (d[j] / m) * half;
      if (pen) ctx.lineTo(px, py); else ctx.moveTo(px, py);
      pen = true;
    }
    ctx.stroke();
    ctx.fillStyle = "#777"; ctx.font = "10px system-ui"; ctx.textAlign = "left";
    ctx.fillText("d_m", 11, top + 10);
    // events: a mark on top
    for (const e of D.events) {
      ctx.fillStyle = eventColour(e);
      const px = x(e.t);
      ctx.beginPath(); ctx.moveTo(px - 4, 1); ctx.lineTo(px + 4, 1); ctx.lineTo(px, top); ctx.fill();
    }
    // seconds
    ctx.fillStyle = "#333"; ctx.font = "11px system-ui"; ctx.textAlign = "center";
    const step = niceStep(D.t_end / 10);
    for (let s = 0; s <= D.t_end + 1e-9; s += step) {
      ctx.textAlign = s === 0 ? "left" : x(s) > w - 30 ? "right" : "center";
      ctx.fillText(s.toFixed(0) + " s", s === 0 ? 8 : Math.min(x(s), w - 8), h - 2);
    }
    if (S) {
      const px = x(S.t);
      ctx.strokeStyle = "#111"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.moveTo(px, top - 2); ctx.lineTo(px, bot + 2); ctx.stroke();
    }
    ctx.strokeStyle = "#56606c"; ctx.lineWidth = 1; ctx.strokeRect(8, top, w - 16, bot - top);
  }
  function niceStep(raw) {
    const p = Math.pow(10, Math.floor(Math.log10(Math.max(raw, 1e-9))));
    for (const f of [1, 2, 5, 10]) if (f * p >= raw) return f * p;
    return 10 * p;
  }
  function _series(key) {
    for (const p of D.plots) for (const s of p.series) if (s.key === key) return s;
    return {};
  }

  // the console's plots (hitl_app/gui/experimenter.py: PLOTS and their colours), over the
  // window around the tick shown; off-road spans shaded, events as thin lines
  function drawPlots() {
    const canvases = el("plots").querySelectorAll("canvas");
    D.plots.forEach((p, n) => drawPlot(canvases[n], p));
  }
  function drawPlot(canvas, p) {
    const [ctx, w, h] = fit(canvas);
    ctx.clearRect(0, 0, w, h);
    // the window around the tick shown, kept within the session (at its start the tick
    // moves from the left edge, at its end to the right one)
    const span = Math.min(WINDOW_BEFORE_S + WINDOW_AFTER_S, D.t_end), now = S ? S.t : 0;
    const t0 = Math.max(0, Math.min(now - WINDOW_BEFORE_S, D.t_end - span)), t1 = t0 + span;
    const L = 48, R = 8, T = 34, B = 18;
    const x = (t) => L + (w - L - R) * ((t - t0) / (t1 - t0));
    const t = D.columns.t;
    ctx.font = "12px system-ui"; ctx.textAlign = "left"; ctx.fillStyle = "#111";
    ctx.fillText(p.title, L, 13);
    // the legend, one line
    let lx = L;
    ctx.font = "11px system-ui";
    for (const s of p.series) {
      ctx.strokeStyle = s.stroke; ctx.lineWidth = 2; ctx.setLineDash(s.dash || []);
      ctx.beginPath(); ctx.moveTo(lx, 24); ctx.lineTo(lx + 16, 24); ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = "#222"; ctx.fillText(s.label, lx + 19, 28);
      lx += 26 + ctx.measureText(s.label).width;
      if (lx > w - 60) break;
    }
    if (!p.series.length) {
      ctx.fillStyle = "#777"; ctx.fillText("not in this log", L, T + 20);
      return;
    }
    // the window's rows and the y range
    let a = 0, b = t.length - 1;
    while (a < t.length && t[a] < t0) a++;
    while (b > 0 && t[b] > t1) b--;
    a = Math.max(0, a - 1); b = Math.min(t.length - 1, b + 1);
    let lo = Infinity, hi = -Infinity;
    for (const s of p.series) {
      const c = D.columns[s.key];
      for (let j = a; j <= b; j++) if (c[j] !== null) { lo = Math.min(lo, c[j]); hi = Math.max(hi, c[j]); }
    }
    if (p.edges) { lo = Math.min(lo, -1.15 * p.edges); hi = Math.max(hi, 1.15 * p.edges); }
    if (!(hi >= lo)) { lo = -1; hi = 1; }
    if (hi - lo < 1e-9) { lo -= 0.5; hi += 0.5; }
    const pad = 0.08 * (hi - lo); lo -= pad; hi += pad;
    const y = (v) => T + (h - T - B) * (1 - (v - lo) / (hi - lo));
    ctx.fillStyle = "rgba(200,16,46,.13)";
    for (const [sa, sb] of D.off_road) {
      if (sb < t0 || sa > t1) continue;
      ctx.fillRect(x(Math.max(sa, t0)), T, x(Math.min(sb, t1)) - x(Math.max(sa, t0)), h - T - B);
    }
    ctx.strokeStyle = "#e3e3e3"; ctx.lineWidth = 1; ctx.fillStyle = "#555";
    ctx.textAlign = "right";
    const ys = niceStep((hi - lo) / 4);
    for (let v = Math.ceil(lo / ys) * ys; v <= hi; v += ys) {
      ctx.beginPath(); ctx.moveTo(L, y(v)); ctx.lineTo(w - R, y(v)); ctx.stroke();
      ctx.fillText(Math.abs(v) < 1e-12 ? "0" : +v.toPrecision(3), L - 4, y(v) + 4);
    }
    ctx.textAlign = "center";
    const xs = niceStep((t1 - t0) / 6);
    for (let s = Math.ceil(t0 / xs) * xs; s <= t1; s += xs) {
      if (s < 0 || s > D.t_end) continue;
      ctx.fillText(s.toFixed(0) + " s", x(s), h - 4);
    }
    if (lo < 0 && hi > 0) {
      ctx.strokeStyle = "#999";
      ctx.beginPath(); ctx.moveTo(L, y(0)); ctx.lineTo(w - R, y(0)); ctx.stroke();
    }
    if (p.edges) { // the road's edges: beyond them the vehicle is off the road
      ctx.strokeStyle = "#c8102e"; ctx.lineWidth = 1.5; ctx.setLineDash([6, 4]);
      for (const v of [p.edges, -p.edges]) {
        ctx.beginPath(); ctx.moveTo(L, y(v)); ctx.lineTo(w - R, y(v)); ctx.stroke();
      }
      ctx.setLineDash([]); ctx.fillStyle = "#c8102e"; ctx.textAlign = "right";
      ctx.fillText("road edge (left)", w - R - 4, y(p.edges) - 3);
      ctx.fillText("road edge (right)", w - R - 4, y(-p.edges) + 12);
      ctx.lineWidth = 1;
    }
    for (const e of D.events) {
      if (e.t < t0 || e.t > t1) continue;
      ctx.strokeStyle = eventColour(e); ctx.globalAlpha = 0.45;
      ctx.beginPath(); ctx.moveTo(x(e.t), T); ctx.lineTo(x(e.t), h - B); ctx.stroke();
      ctx.globalAlpha = 1;
    }
    ctx.save();
    ctx.beginPath(); ctx.rect(L, T, w - L - R, h - T - B); ctx.clip();
    for (const s of p.series) {
      const c = D.columns[s.key];
      ctx.strokeStyle = s.stroke; ctx.lineWidth = s.width || 1.5; ctx.setLineDash(s.dash || []);
      ctx.beginPath();
      let pen = false;
      for (let j = a; j <= b; j++) {
        if (c[j] === null) { pen = false; continue; }
        if (pen) ctx.lineTo(x(t[j]), y(c[j])); else ctx.moveTo(x(t[j]), y(c[j]));
        pen = true;
      }
      ctx.stroke();
    }
    ctx.restore();
    ctx.setLineDash([]);
    if (S) {
      ctx.strokeStyle = "#111"; ctx.lineWidth = 1.5;
      ctx.beginPath(); ctx.moveTo(x(S.t), T - 2); ctx.lineTo(x(S.t), h - B); ctx.stroke();
    }
    ctx.strokeStyle = "#888"; ctx.lineWidth = 1; ctx.strokeRect(L, T, w - L - R, h - T - B);
  }

  // ------------------------------------------------------------------ the readout, events
  function drawReadout() {
    const r = S.readout, wi = r.whatif;
    const W = (v) => (wi ? '<td class="w">' + v + "</td>" : "");
    const rows = [
      ["d_m: tip to target", fmt(r.d_m) + " m" + side(r.d_m), wi ? fmt(wi.d_m) + " m" + side(wi.d_m) : ""],
      ["d_v: vehicle to road centre", fmt(r.d_v) + " m" + side(r.d_v) +
        (r.off_road ? ' <span class="bad">off road</span>' : ""),
        wi ? fmt(wi.d_v) + " m" + side(wi.d_v) +
          (wi.d_v !== null && Math.abs(wi.d_v) > D.road_half ? " off road" : "") : ""],
      ["psi: heading to road", fmt(r.psi) + " rad", wi ? fmt(wi.psi) + " rad" : ""],
      ["u_h: participant's input", sgn(r.u_h) + (r.input ? ' <span class="dev">' +
        esc(r.input) + "</span>" : ""), wi ? sgn(wi.u_h) : ""],
      ["u_a: automation's input", sgn(r.u_a), wi ? sgn(wi.u_a) : ""],
      ["K\u0302_h: estimated gain", vec(r.K_h_hat), wi ? vec(wi.K_h_hat) : ""],
      ["K_a: automation's gain", vec(r.K_a), wi ? vec(wi.K_a) : ""],
    ];
    if (D.whatif) rows.push(["RMSE of d_m, whole session", fmt(D.whatif.rmse_logged) + " m",
                             fmt(D.whatif.rmse) + " m"]);
    el("readout").innerHTML = "<table>" +
      '<tr class="h"><td>at tick ' + r.k + ", t = " + fmt(r.t, 2) + ' s</td><td class="n">logged</td>' +
      W("what-if") + "</tr>" +
      rows.map((x) => "<tr><td>" + x[0] + '</td><td class="n">' + x[1] + "</td>" + W(x[2]) + "</tr>").join("") +
      "</table>";
  }
  let shownEvent = -2;
  function markEvent() {
    let now = -1;
    D.events.forEach((e, n) => { if (e.i <= S.i) now = n; });
    if (now === shownEvent) return;
    const rows = el("evlist").children;
    if (shownEvent >= 0 && rows[shownEvent]) rows[shownEvent].classList.remove("now");
    if (now >= 0 && rows[now]) {
      rows[now].classList.add("now");
      const box = el("events"), row = rows[now];
      if (row.offsetTop < box.scrollTop + 24 || row.offsetTop > box.scrollTop + box.clientHeight - 24)
        box.scrollTop = row.offsetTop - 40;
    }
    shownEvent = now;
  }
  function buildEvents() {
    const list = el("evlist");
    const mark = { design: "K", "off road": "!", estimate: "~" };
    for (const e of D.events) {
      const row = document.createElement("div");
      row.className = "ev " + e.level_name + " " + e.kind.replace(" ", "-");
      row.innerHTML = '<span class="t"></span><span class="k"></span><span class="m"></span>';
      row.children[0].textContent = e.t.toFixed(2) + " s";
      row.children[1].textContent = mark[e.kind] || (e.level >= 3 ? "!" : "\u00b7");
      row.children[2].textContent = e.text;
      row.title = "tick " + e.tick + " (" + e.level_name + ")";
      row.addEventListener("click", () => send({ type: "seek", tick: e.tick }));
      list.appendChild(row);
    }
    if (!D.events.length) list.textContent = "No events in this log.";
  }

  // one render per animation frame, however many states came (8x sends 25 a second)
  let pending = false;
  function schedule() {
    if (pending) return;
    pending = true;
    requestAnimationFrame(() => { pending = false; render(); });
  }
  function render() {
    if (!D || !S) return;
    el("tick").textContent = S.k + " / " + D.last_tick;
    el("time").textContent = S.t.toFixed(2) + " s / " + D.t_end.toFixed(1) + " s";
    el("play").innerHTML = S.playing ? "&#x275A;&#x275A; Pause" : "&#x25B6; Play";
    el("paused").textContent = S.playing ? "playing at " + S.speed + "\u00d7" : "paused";
    el("offroad").style.display = S.readout.off_road ? "block" : "none";
    for (const b of el("speeds").querySelectorAll("button"))
      b.classList.toggle("on", Number(b.dataset.v) === S.speed);
    drawReadout();
    drawTimeline();
    drawPlots();
    markEvent();
    window.__replayDrawn = S; // for tests: the state the page shows
  }

  // ------------------------------------------------------------------ controls
  function setup() {
    el("title").textContent = D.title;
    el("file").textContent = D.file + (D.end_reason ? " \u00b7 ended: " + D.end_reason : "");
    document.title = "Replay: " + D.title;
    if (D.whatif) {
      const w = el("whatif");
      w.style.display = "inline";
      w.textContent = "what-if: " + D.whatif.set.join(" ") + " (dotted lines, magenta tip)";
      w.title = "the re-run with these settings; the participant modelled as " + D.whatif.model;
      document.querySelector("#legend .wi").style.display = "block";
    }
    for (const v of D.speeds) {
      const b = document.createElement("button");
      b.dataset.v = v;
      b.textContent = v + "\u00d7";
      b.addEventListener("click", () => send({ type: "speed", value: v }));
      el("speeds").appendChild(b);
    }
    for (const p of D.plots) el("plots").appendChild(document.createElement("canvas"));
    buildEvents();
    el("play").addEventListener("click", () => send({ type: "toggle" }));
    el("start").addEventListener("click", () => send({ type: "seek", tick: D.first_tick }));
    el("back").addEventListener("click", (ev) => send({ type: "step", n: ev.shiftKey ? -25 : -1 }));
    el("fwd").addEventListener("click", (ev) => send({ type: "step", n: ev.shiftKey ? 25 : 1 }));
    const tl = el("timeline");
    let dragging = false, lastSent = 0;
    const seekAt = (ev, force) => {
      const r = tl.getBoundingClientRect();
      const f = Math.min(1, Math.max(0, (ev.clientX - r.left - 8) / (r.width - 16)));
      const now = performance.now();
      if (force || now - lastSent > 50) { lastSent = now; send({ type: "seek", t: f * D.t_end }); }
    };
    tl.addEventListener("pointerdown", (ev) => { dragging = true; tl.setPointerCapture(ev.pointerId); seekAt(ev, true); });
    tl.addEventListener("pointermove", (ev) => { if (dragging) seekAt(ev, false); });
    tl.addEventListener("pointerup", (ev) => { if (dragging) seekAt(ev, true); dragging = false; });
    document.addEventListener("keydown", (ev) => {
      if (ev.key === " ") { send({ type: "toggle" }); ev.preventDefault(); }
      else if (ev.key === "ArrowRight") send({ type: "step", n: ev.shiftKey ? 25 : 1 });
      else if (ev.key === "ArrowLeft") send({ type: "step", n: ev.shiftKey ? -25 : -1 });
      else if (ev.key === "Home") send({ type: "seek", tick: D.first_tick });
    });
    window.addEventListener("resize", schedule);
  }

  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    const sock = new WebSocket(url);
    ws = sock;
    sock.onopen = () => { retryMs = 500; send({ type: "hello" }); };
    sock.onmessage = (ev) => {
      let msg;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      if (msg.type === "state") { S = msg; window.__replayState = S; schedule(); }
    };
    sock.onclose = () => {
      if (ws !== sock) return;
      setTimeout(connect, retryMs);
      retryMs = Math.min(5000, retryMs * 2);
    };
  }

  fetch("/replay.json", { cache: "no-store" })
    .then((r) => { if (!r.ok) throw new Error("HTTP " + r.status); return r.json(); })
    .then((data) => { D = data; setup(); connect(); })
    .catch((e) => fail("Cannot load the recording: " + e + ". Open the link the command printed."));
  fetch("/config.json", { cache: "no-store" })
    .then((r) => r.json())
    .then((cfg) => {
      // as the participant's page: the scene's frame on the other loopback name (a process
      // of its own for its WebGL); the token is in both paths
      const swap = { "localhost": "127.0.0.1", "127.0.0.1": "localhost" };
      const host = swap[location.hostname] || location.hostname;
      const port = location.port ? ":" + location.port : "";
      const wsProto = location.protocol === "https:" ? "wss://" : "ws://";
      const dpr = Number(new URLSearchParams(location.search).get("dpr"));
      const token = cfg.view_path || "/";
      el("view").src = location.protocol + "//" + host + port + token + "view?websocket=" +
        wsProto + host + ":" + Number(cfg.viser_port) + token +
        (dpr > 0 && dpr <= 4 ? "&fixedDpr=" + dpr : "");
    })
    .catch(() => fail("Cannot reach the replay's server."));
})();
