// hitl_app: in the scene's frame (gui/viewer.py puts it before viser's own script). It stamps,
// on this document's timeline (performance.now()), the arrival of each scene update that
// carries the tick marker (hitl_app/gui/participant.py, TICK_NODE at (tick, input seq, run))
// and the animation frame that applied it and drew the scene, and posts both to the wrapper
// page (static/page.js), which moves them onto its own timeline (performance.timeOrigin).
// viser decodes its websocket in a worker and applies the queued updates in its render loop
// (one requestAnimationFrame callback: apply, then draw); so: a listener on the worker's
// messages (added before viser's own handler) and a check after every frame callback.
// "run" numbers the sessions the scene has shown: a new session's ticks start again at 0,
// so the ticks of the one before that arrived but were never drawn (the frame did not draw
// while it ended: a hidden tab, a stalled renderer) are dropped, never waited for.
(function () {
  "use strict";
  const NODE = "/hitl_tick";
  const arrived = []; // [tick, seq, t_received, run], oldest first, all of one run
  let drawnTick = -1, drawnRun = null;
  let frames = 0;
  // counts, for tests and the bench: updates with a marker, frames that drew a new tick
  const probe = { arrived: 0, drawn: 0, tick: -1, run: null, queued: () => arrived.length };
  window.__hitlProbe = probe;
  const post = (msg) => {
    msg.hitl = "frame";
    msg.origin = performance.timeOrigin;
    try { window.parent.postMessage(msg, "*"); } catch (e) { /* no parent */ }
  };

  const NativeWorker = window.Worker;
  if (NativeWorker) {
    window.Worker = function (url, opts) {
      const w = new NativeWorker(url, opts);
      w.addEventListener("message", (ev) => {
        const d = ev.data;
        if (!d || d.type !== "message_batch" || !Array.isArray(d.messages)) return;
        const now = performance.now();
        for (const m of d.messages) {
          if (m && m.type === "SetPositionMessage" && m.name === NODE && m.position) {
            const run = Math.round(m.position[2]);
            if (arrived.length && arrived[arrived.length - 1][3] !== run) arrived.length = 0;
            arrived.push([Math.round(m.position[0]), Math.round(m.position[1]), now, run]);
            probe.arrived += 1;
          }
        }
        if (arrived.length > 200) arrived.splice(0, arrived.length - 200);
      });
      return w;
    };
    window.Worker.prototype = NativeWorker.prototype;
  }

  let lastTs = null;
  function afterFrame(ts) {
    if (ts !== lastTs) { frames += 1; lastTs = ts; } // one frame may run several callbacks
    if (!arrived.length) return;
    const m = window.__viserMutable;
    const obj = m && m.nodeRefFromName && m.nodeRefFromName[NODE];
    if (!obj) return;
    const tick = Math.round(obj.position.x), run = Math.round(obj.position.z);
    if (tick === drawnTick && run === drawnRun) return;
    drawnTick = tick;
    drawnRun = run;
    probe.tick = tick;
    probe.run = run;
    if (arrived[0][3] !== run) return; // a tick of the run before (the queue holds the next)
    const now = performance.now();
    // the update that brought this tick (older ones were drawn over, or with it)
    let hit = null;
    while (arrived.length && arrived[0][0] <= tick) hit = arrived.shift();
    if (hit === null || hit[0] !== tick) return;
    probe.drawn += 1;
    post({ type: "drawn", k: tick, run: run, seq: hit[1], t_rx: hit[2], t_drawn: now });
  }

  const nativeRaf = window.requestAnimationFrame.bind(window);
  window.requestAnimationFrame = function (cb) {
    return nativeRaf(function (ts) {
      try { cb(ts); } finally { afterFrame(ts); }
    });
  };

  let t0 = performance.now();
  setInterval(() => {
    const now = performance.now();
    probe.fps = (1000 * frames) / Math.max(now - t0, 1);
    post({ type: "fps", fps: probe.fps });
    frames = 0;
    t0 = now;
  }, 1000);
})();
