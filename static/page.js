// hitl_app participant page: the steering controls, the screens and the readout around the
// scene (hitl_app/gui/page_server.py has the protocol). The scene is viser's canvas in a frame
// that takes no clicks and no focus: every key and pointer event is this page's.
// To the server: hello, gamepad {axes, buttons, id, seq}, keys {value, seq}, slider {value,
// seq}, ready {}, visibility {hidden}, display {samples, fps, renderer, rtt_ms}, ping {t}.
// From it: device {device}, page {...}, dev {d_m, off_road, k, run}, pong {t}, hint {text}
// (another device than the session's was used), role {role} (a newer page took over).
// The display latency (hitl_app/session/display.py): each change of input gets a number
// (seq) and a stamp; the scene's frame (static/view-probe.js) tells when the tick that took
// it in arrived and was drawn; the readout of a tick is shown when its frame is drawn.
// "Right" is positive for every device; the server maps it to the model (session/hub.py).
// The socket reconnects by itself (0.5 s, doubling to 5 s).
(function () {
  "use strict";
  const POLL_MS = 20; // 50 Hz: at least one fresh gamepad value per 40 ms tick
  const KEY_REPEAT_MS = 100; // a held key is repeated (the server releases a silent one)
  const SLIDER_MIN_MS = 20; // slider values at most every 20 ms while dragged
  let ws = null;
  let retryMs = 500;
  let device = "none";
  let state = { slider: { full_scale: 1, spring: true } };
  const keys = { left: false, right: false };
  const el = (id) => document.getElementById(id);

  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
  }

  // ------------------------------------------------------------------ display latency
  // numbers go on rising across reloads (a page makes far fewer than one change a ms): a
  // reloaded page's inputs are never older than the last page's in the session's eyes
  // Each device has its own latest number (lastSeq): a message carries its own device's,
  // never another's (with one number for all, the pad's poll, every 20 ms, could send the
  // slider's while the slider's message waited out its 20 ms: the slider's then went without).
  let seq = Date.now();
  const lastSeq = { keys: -1, slider: -1, gamepad: -1 };
  const stamps = new Map(); // seq -> [t_in, t_sent, kind] on this page's timeline (ms)
  const samples = []; // [seq, tick, sent - in, received - in, drawn - in], to the server
  window.__hitlSamples = []; // the same in wall time (timeOrigin + t), for the bench
  const rtts = [];
  let fps = null, renderer = null, lastDrawn = -1e9;
  const devs = []; // readouts waiting for their tick's frame: [k, msg], all of one run

  function newInput(kind) {
    seq += 1;
    lastSeq[kind] = seq;
    stamps.set(seq, [performance.now(), NaN, kind]);
    if (stamps.size > 500) stamps.delete(stamps.keys().next().value);
    return seq;
  }
  // only the first message of a change carries its number: a repeat (a held key, a pad that
  // did not move) that reaches a session started later is no new input
  function sendInput(obj) {
    const s = lastSeq[obj.type];
    const st = stamps.get(s);
    if (st && st[2] === obj.type && !(st[1] >= 0)) { st[1] = performance.now(); obj.seq = s; }
    send(obj);
  }
  function webglRenderer() {
    try {
      const gl = document.createElement("canvas").getContext("webgl");
      const ext = gl && gl.getExtension("WEBGL_debug_renderer_info");
      return String(gl.getParameter(ext ? ext.UNMASKED_RENDERER_WEBGL : gl.RENDERER)).slice(0, 200);
    } catch (e) { return "unknown (no WebGL)"; }
  }
  function median(a) {
    const b = a.slice().sort((x, y) => x - y);
    return b.length ? b[Math.floor(b.length / 2)] : null;
  }
  function onDrawn(d) {
    const shift = Number(d.origin) - performance.timeOrigin; // the frame's clock -> ours
    const tRx = Number(d.t_rx) + shift, tDr = Number(d.t_drawn) + shift;
    if (!Number.isFinite(tRx) || !Number.isFinite(tDr)) return;
    lastDrawn = performance.now();
    for (const [s, st] of stamps) {
      if (s > d.seq) break;
      stamps.delete(s);
      const [tIn, tSent] = st;
      if (!(tSent >= tIn) || tIn > tRx) continue;
      const r = (x) => Math.round(x * 10) / 10; // 0.1 ms: the message stays small
      samples.push([s, d.k, r(tSent - tIn), r(tRx - tIn), r(tDr - tIn)]);
      const o = performance.timeOrigin;
      window.__hitlSamples.push([s, d.k, o + tIn, o + tSent, o + tRx, o + tDr]);
    }
    if (samples.length > 640) samples.splice(0, samples.length - 640);
    if (window.__hitlSamples.length > 5000) window.__hitlSamples.splice(0, 1000);
    showDrawnDeviation(d.k, d.run);
  }
  window.addEventListener("message", (ev) => {
    const d = ev.data;
    if (!d || d.hitl !== "frame" || ev.source !== el("view").contentWindow) return;
    if (d.type === "drawn") onDrawn(d);
    else if (d.type === "fps" && Number.isFinite(d.fps)) fps = d.fps;
  });
  setInterval(() => {
    if (renderer === null) renderer = webglRenderer();
    const batch = samples.splice(0, 48); // at most 48 a second (MAX_MESSAGE: 4096 bytes)
    if (!batch.length && fps === null) return;
    const rtt = median(rtts);
    send({ type: "display", samples: batch, fps: fps === null ? null : Math.round(fps * 10) / 10,
           renderer: renderer, rtt_ms: rtt === null ? null : Math.round(rtt * 10) / 10 });
  }, 1000);
  setInterval(() => send({ type: "ping", t: performance.now() }), 2000);

  // ------------------------------------------------------------------ the scene's frame
  fetch("/config.json", { cache: "no-store" })
    .then((r) => r.json())
    .then((cfg) => {
      // localhost and 127.0.0.1 are different sites: the browser renders the scene in a
      // process of its own, so its WebGL never delays this page's gamepad polling.
      const swap = { "localhost": "127.0.0.1", "127.0.0.1": "localhost" };
      const host = swap[location.hostname] || location.hostname;
      const port = location.port ? ":" + location.port : "";
      const wsProto = location.protocol === "https:" ? "wss://" : "ws://";
      // ?dpr=x on this page renders the scene at a fixed pixel ratio (slow machines, tests)
      const dpr = Number(new URLSearchParams(location.search).get("dpr"));
      // both paths carry the participant's token (the other host gets no cookie)
      const token = cfg.view_path || "/";
      el("view").src = location.protocol + "//" + host + port + token + "view?websocket=" +
        wsProto + host + ":" + Number(cfg.viser_port) + token +
        (dpr > 0 && dpr <= 4 ? "&fixedDpr=" + dpr : "");
    })
    .catch(() => { el("link").textContent = "cannot reach the server"; });

  // ------------------------------------------------------------------ socket
  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    const sock = new WebSocket(url);
    ws = sock;
    sock.onopen = () => {
      retryMs = 500;
      el("link").textContent = "connected";
      send({ type: "hello", page: "participant" });
      send({ type: "visibility", hidden: document.hidden });
    };
    sock.onclose = () => {
      if (ws === sock) ws = null;
      el("link").textContent = "reconnecting…";
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, 5000);
    };
    sock.onerror = () => sock.close();
    sock.onmessage = (ev) => {
      let msg = null;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      if (!msg || typeof msg !== "object") return;
      if (msg.type === "device") { if (String(msg.device) !== device) setDevice(String(msg.device)); }
      else if (msg.type === "page") showPage(msg);
      else if (msg.type === "dev") queueDeviation(msg);
      else if (msg.type === "pong" && Number.isFinite(msg.t)) {
        rtts.push(performance.now() - msg.t);
        if (rtts.length > 5) rtts.shift();
      }
      else if (msg.type === "role" && msg.role === "watcher") {
        el("link").textContent = "watching only: a newer page with this link took over";
      }
      else if (msg.type === "hint") showHint(String(msg.text || ""));
    };
  }

  // ------------------------------------------------------------------ what is shown
  function setDevice(d) {
    device = d;
    dragging = dragging && d === "slider"; // a drag ends with its control
    const steer = el("steer"), hint = el("hint");
    steer.style.display = d === "slider" ? "block" : "none";
    hint.style.display = d === "slider" ? "none" : "block";
    if (d === "keyboard") {
      hint.innerHTML = 'Steer with the arrow keys: <span class="key" id="k-left">&larr;</span>' +
        ' left &nbsp; right <span class="key" id="k-right">&rarr;</span>';
      showKeys();
    } else if (d === "gamepad") {
      hint.textContent = "Steer with the gamepad's left stick: push it left or right.";
      pollPad();
    } else if (d === "simulated") {
      hint.textContent = "A simulated participant steers this session.";
    } else {
      hint.textContent = "";
    }
    setSlider(0, false);
  }

  // another device than the session's was used: the server says which one steers
  let hintTimer = null;
  function showHint(text) {
    let node = el("wrong-device");
    if (!node) {
      node = document.createElement("div");
      node.id = "wrong-device";
      node.setAttribute("role", "alert");
      node.style.cssText = "position:fixed;left:50%;top:64px;transform:translateX(-50%);" +
        "background:#fff4d6;color:#4a3000;border:2px solid #c98a00;border-radius:8px;" +
        "padding:10px 18px;font-size:20px;z-index:50;max-width:90vw;text-align:center";
      document.body.appendChild(node);
    }
    node.textContent = text;
    node.style.display = text ? "block" : "none";
    clearTimeout(hintTimer);
    hintTimer = setTimeout(() => { node.style.display = "none"; }, 4000);
  }

  function showPage(msg) {
    if (msg.slider && typeof msg.slider === "object") state.slider = msg.slider;
    // the device comes only in "device" messages (the server's state, in order): a page
    // message's own copy could be older (a session's start drew the slider's range while its
    // device still read the last session's: the slider, shown, was hidden and shown again
    // under the participant's press, and the drag was dead for the whole session)
    el("label").textContent = typeof msg.label === "string" ? msg.label : "";
    el("label").style.display = msg.label ? "inline-block" : "none";
    const s = msg.screen;
    const screen = el("screen");
    // a card over the scene (countdown, pause) hides the off-road banner behind it
    document.body.classList.toggle("screen-over", Boolean(s && s.over));
    if (!s) { screen.style.display = "none"; return; }
    screen.style.display = "flex";
    screen.className = s.over ? "over" : "";
    el("s-title").textContent = s.title || "";
    el("s-big").textContent = s.big || "";
    el("s-big").style.display = s.big ? "block" : "none";
    el("s-text").textContent = s.text || "";
    el("s-text").className = s.left ? "" : "center";
    // a questionnaire item (static/questionnaire.js draws it and sends the answer)
    if (window.hitlForm) {
      if (s.form) { window.hitlForm.show(s.form, send); return; }
      window.hitlForm.hide();
    }
    const b = el("s-button");
    b.style.display = s.button ? "inline-block" : "none";
    b.textContent = s.button || "";
    if (s.button) b.focus();
  }

  // the readout and the banner of tick k are shown when the frame draws tick k (the same
  // state as the scene); without word from the frame for 0.5 s, at once. A session's ticks
  // start again at 0: "run" (the scene's count of sessions, as on the frame's tick marker)
  // tells a new session's readouts from the last one's, which are dropped, not waited for.
  function queueDeviation(msg) {
    if (!Number.isInteger(msg.k) || msg.k < 0) { devs.length = 0; showDeviation(msg); return; }
    if (devs.length && devs[devs.length - 1][1].run !== msg.run) devs.length = 0;
    devs.push([msg.k, msg]);
    if (devs.length > 100) devs.shift();
    if (performance.now() - lastDrawn > 500) { devs.length = 0; showDeviation(msg); }
  }
  function showDrawnDeviation(k, run) {
    if (!devs.length || devs[0][1].run !== run) return; // the frame drew another session's
    let hit = null;
    while (devs.length && devs[0][0] <= k) hit = devs.shift()[1];
    if (hit !== null) showDeviation(hit);
  }

  function showDeviation(msg) {
    const d = msg.d_m;
    const node = el("dev");
    if (typeof d !== "number" || !Number.isFinite(d)) {
      node.textContent = "Tip to target: –";
    } else {
      const a = Math.abs(d);
      const cls = a < 0.1 ? "ok" : a < 0.3 ? "warn" : "bad";
      // d_m > 0 is the tip left of its target on this screen (sim/plant.py)
      const side = a < 0.005 ? "" : d > 0 ? " left of it" : " right of it";
      node.className = cls;
      node.innerHTML = "Tip to target: <b>" + a.toFixed(2) + " m</b>" + side;
    }
    el("offroad").style.display = msg.off_road ? "block" : "none";
  }

  el("s-button").addEventListener("click", () => {
    send({ type: "ready" });
    el("s-button").style.display = "none";
  });

  // ------------------------------------------------------------------ slider
  const steer = el("steer"), thumb = el("thumb");
  let dragging = false, sliderValue = 0, lastSent = 0, pendingSend = null;

  function setSlider(v, emit) {
    const fs = Number(state.slider.full_scale) || 1;
    const was = sliderValue;
    sliderValue = Math.max(-fs, Math.min(fs, v));
    if (emit && sliderValue !== was) newInput("slider");
    thumb.style.left = (50 + 50 * sliderValue / fs) + "%";
    steer.setAttribute("aria-valuenow", sliderValue.toFixed(3));
    if (emit) sendSlider();
  }

  function sendSlider() {
    const now = performance.now();
    if (now - lastSent >= SLIDER_MIN_MS) {
      lastSent = now;
      sendInput({ type: "slider", value: sliderValue });
    } else if (pendingSend === null) {
      pendingSend = setTimeout(() => { pendingSend = null; sendSlider(); },
                               SLIDER_MIN_MS - (now - lastSent));
    }
  }

  function sliderAt(ev) {
    const r = steer.getBoundingClientRect();
    if (!(r.width > 48)) return; // hidden: a width of 0 read as full deflection
    const fs = Number(state.slider.full_scale) || 1;
    const half = Math.max(r.width / 2 - 24, 1); // the thumb's centre reaches the ends
    setSlider(fs * (ev.clientX - (r.left + r.width / 2)) / half, true);
  }

  function grab(ev) {
    dragging = true;
    steer.setPointerCapture(ev.pointerId);
    sliderAt(ev);
  }
  steer.addEventListener("pointerdown", (ev) => {
    if (device !== "slider") return;
    grab(ev);
    ev.preventDefault();
  });
  // a button held down over the slider is a drag, wherever it was pressed: a press that
  // landed on a screen going away (the last session's end card, at a session's start) left
  // the slider dead under a participant who held and moved it, for the whole session
  steer.addEventListener("pointermove", (ev) => {
    if (dragging) sliderAt(ev);
    else if (device === "slider" && (ev.buttons & 1)) grab(ev);
  });
  function release() {
    if (!dragging) return;
    dragging = false;
    if (state.slider.spring !== false) setSlider(0, true); // springs back, as a joystick
  }
  steer.addEventListener("pointerup", release);
  steer.addEventListener("pointercancel", release);
  steer.addEventListener("lostpointercapture", release);

  // ------------------------------------------------------------------ keyboard
  function keyValue() { return (keys.right ? 1 : 0) - (keys.left ? 1 : 0); }
  function showKeys() {
    const l = el("k-left"), r = el("k-right");
    if (l) l.className = "key" + (keys.left ? " on" : "");
    if (r) r.className = "key" + (keys.right ? " on" : "");
  }

  function onKey(ev, down) {
    if ((ev.key === "Enter" || ev.key === " ") && down && el("s-button").style.display !== "none"
        && el("screen").style.display !== "none") {
      ev.preventDefault();
      el("s-button").click();
      return;
    }
    if (ev.key !== "ArrowLeft" && ev.key !== "ArrowRight") return;
    ev.preventDefault();
    const before = keyValue();
    if (ev.key === "ArrowLeft") keys.left = down; else keys.right = down;
    if (keyValue() !== before) newInput("keys"); // a press or a release; the OS's repeats are not
    sendInput({ type: "keys", value: keyValue() });
    showKeys();
  }

  window.addEventListener("keydown", (ev) => onKey(ev, true));
  window.addEventListener("keyup", (ev) => onKey(ev, false));
  window.addEventListener("blur", () => {
    if (keys.left || keys.right) {
      keys.left = keys.right = false;
      newInput("keys");
      sendInput({ type: "keys", value: 0 });
      showKeys();
    }
  });
  setInterval(() => {
    if (keys.left || keys.right) send({ type: "keys", value: keyValue() });
  }, KEY_REPEAT_MS);

  // ------------------------------------------------------------------ gamepad
  function finite(v) { return typeof v === "number" && Number.isFinite(v) ? v : null; }
  let lastAxis = null, padSentAt = -1e9;
  const PAD_IDLE_MS = 500;

  function firstPad() {
    if (!navigator.getGamepads) return null;
    const pads = navigator.getGamepads() || [];
    for (const p of pads) if (p && p.connected !== false) return p;
    return null;
  }

  function pollPad() {
    let pad = null;
    try { pad = firstPad(); } catch (e) { pad = null; }
    if (device === "gamepad") {
      el("hint").textContent = pad
        ? "Steer with the gamepad's left stick: push it left or right."
        : "No gamepad found: connect it and press one of its buttons.";
    }
    if (!pad) return;
    const a0 = finite((pad.axes || [])[0]);
    const moved = a0 !== lastAxis;
    if (moved) { lastAxis = a0; newInput("gamepad"); } // the stick moved: a new input
    // a pad that does not steer this session (the console's device test, the wrong-device
    // hint) is sent when its stick moves and twice a second: at 50 a second beside a dragged
    // slider (up to 50) the socket was past its 100 a second, and the page server keeps only
    // the newest of what comes faster (a slider's change could give way to a pad's poll)
    const now = performance.now();
    if (device !== "gamepad" && !moved && now - padSentAt < PAD_IDLE_MS) return;
    padSentAt = now;
    sendInput({
      type: "gamepad",
      id: String(pad.id).slice(0, 64),
      axes: Array.from(pad.axes || []).slice(0, 8).map(finite),
      buttons: Array.from(pad.buttons || []).slice(0, 16)
        .map((b) => finite(typeof b === "object" && b !== null ? b.value : b)),
    });
  }

  document.addEventListener("visibilitychange", () =>
    send({ type: "visibility", hidden: document.hidden }));
  setInterval(pollPad, POLL_MS);
  connect();
})();
