// hitl_app wrapper page: gamepad, arrow keys and visibility to the side server's websocket.
// Protocol (JSON text): hello, gamepad {axes, buttons, id}, keys {value}, visibility {hidden};
// from the server: device {device}, the session's input device. With "keyboard" a shield
// covers the view: a click on the scene keeps the focus (and the arrow keys) on this page.
// The socket reconnects by itself (0.5 s, doubling to 5 s). The server reads axis 0.
(function () {
  "use strict";
  const POLL_MS = 20; // 50 Hz: at least one fresh value per 40 ms tick
  const KEY_REPEAT_MS = 100;
  let ws = null;
  let retryMs = 500;
  const keys = { left: false, right: false };
  const el = (id) => document.getElementById(id);

  function show(id, text, cls) {
    const node = el(id);
    if (node) { node.textContent = text; node.className = cls || ""; }
  }

  function send(obj) {
    if (ws && ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify(obj));
  }

  function connect() {
    const url = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + "/ws";
    const sock = new WebSocket(url);
    ws = sock;
    sock.onopen = () => {
      retryMs = 500;
      show("link", "connected", "ok");
      send({ type: "hello", page: "participant" });
      send({ type: "visibility", hidden: document.hidden });
    };
    sock.onclose = () => {
      if (ws === sock) ws = null;
      show("link", "reconnecting…", "warn");
      setTimeout(connect, retryMs);
      retryMs = Math.min(retryMs * 2, 5000);
    };
    sock.onerror = () => sock.close();
    sock.onmessage = (ev) => {
      let msg = null;
      try { msg = JSON.parse(ev.data); } catch (e) { return; }
      if (msg && msg.type === "device") keyboardMode(msg.device === "keyboard");
    };
  }

  function keyboardMode(on) {
    let shield = el("shield");
    if (on && !shield) {
      shield = document.createElement("div");
      shield.id = "shield";
      shield.title = "steer with the arrow keys";
      shield.addEventListener("mousedown", (ev) => { ev.preventDefault(); el("bar").focus(); });
      document.body.appendChild(shield);
    } else if (!on && shield) {
      shield.remove();
    }
    if (on) {
      if (document.activeElement !== el("bar")) el("bar").focus();
      show("keys", "arrow keys: ready", "ok");
    } else {
      show("keys", "arrow keys: click this bar first", "");
    }
  }

  function finite(v) { return typeof v === "number" && Number.isFinite(v) ? v : null; }

  function firstPad() {
    if (!navigator.getGamepads) return null;
    const pads = navigator.getGamepads() || [];
    for (const p of pads) if (p && p.connected !== false) return p;
    return null;
  }

  function poll() {
    let pad = null;
    try { pad = firstPad(); } catch (e) { pad = null; }
    if (!pad) { show("pad", "no gamepad", "warn"); return; }
    show("pad", "gamepad: " + String(pad.id).slice(0, 40), "ok");
    send({
      type: "gamepad",
      id: String(pad.id).slice(0, 64),
      axes: Array.from(pad.axes || []).slice(0, 8).map(finite),
      buttons: Array.from(pad.buttons || []).slice(0, 16)
        .map((b) => finite(typeof b === "object" && b !== null ? b.value : b)),
    });
  }

  function keyValue() { return (keys.right ? 1 : 0) - (keys.left ? 1 : 0); }

  function onKey(ev, down) {
    if (ev.key !== "ArrowLeft" && ev.key !== "ArrowRight") return;
    ev.preventDefault();
    if (ev.key === "ArrowLeft") keys.left = down; else keys.right = down;
    send({ type: "keys", value: keyValue() });
    show("keys", "arrow keys: " + ["left", "none", "right"][keyValue() + 1], "ok");
  }

  window.addEventListener("keydown", (ev) => onKey(ev, true));
  window.addEventListener("keyup", (ev) => onKey(ev, false));
  window.addEventListener("blur", () => {
    if (keys.left || keys.right) { keys.left = keys.right = false; send({ type: "keys", value: 0 }); }
  });
  document.addEventListener("visibilitychange", () =>
    send({ type: "visibility", hidden: document.hidden }));
  setInterval(poll, POLL_MS);
  setInterval(() => { if (keys.left || keys.right) send({ type: "keys", value: keyValue() }); },
              KEY_REPEAT_MS);
  connect();
})();
