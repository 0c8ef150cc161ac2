// hitl_app participant page: one questionnaire item full screen (hitl_app/gui/questionnaire.py
// builds the screen message). Next stays disabled until a required item is answered; after
// Next the page waits for the server's next item (an answer refused comes back with its
// reason). Mouse or touch, and keys: 1-9 pick a box or an option, the arrow keys move the
// slider's mark (the first press puts it in the middle), Enter is Next.
(function () {
  "use strict";
  const css = `
  #form { display: none; text-align: left; margin-top: 4px; }
  #screen.asking { align-items: safe center; overflow-y: auto; }
  #card.asking { max-width: 60em; width: 90vw; padding: 12px 28px 16px; box-sizing: border-box;
    margin: auto 0; }
  #card.asking #s-title { font-size: 28px; text-align: center; margin: 0 0 6px; }
  #card.asking #s-text { font-size: 18px; line-height: 1.4; margin-bottom: 8px; }
  .q-progress { font-size: 17px; color: #444; text-align: center; margin-bottom: 6px; }
  .q-bar { height: 8px; background: #d0d5db; border-radius: 4px; margin: 0 0 14px; }
  .q-bar div { height: 100%; background: #1746d1; border-radius: 4px; }
  .q-text { font-size: 27px; font-weight: 700; line-height: 1.35; margin: 8px 0 6px; }
  .q-hint { font-size: 18px; color: #444; margin-bottom: 8px; }
  .q-req { font-size: 16px; color: #555; margin-bottom: 16px; }
  .q-likert { display: flex; gap: 10px; margin: 18px 0 4px; }
  .q-likert button { flex: 1; min-height: 64px; font-size: 26px; font-weight: 700;
    border: 2px solid #333; border-radius: 8px; background: #fff; cursor: pointer; }
  .q-likert button.on, .q-choice button.on { background: #1746d1; color: #fff;
    border-color: #000; }
  .q-labels { display: flex; gap: 10px; font-size: 17px; color: #222; }
  .q-labels span { flex: 1; text-align: center; }
  .q-labels.ends { justify-content: space-between; }
  .q-labels.ends span { flex: none; }
  .q-vas { position: relative; height: 70px; margin: 18px 16px 4px; cursor: pointer;
    touch-action: none; border-radius: 8px; }
  .q-vas:focus { outline: none; }
  .q-vas:focus-visible { outline: 3px dashed #1746d1; outline-offset: 6px; }
  .q-vas .line { position: absolute; left: 0; right: 0; top: 33px; height: 4px;
    background: #222; }
  .q-vas .tick { position: absolute; top: 21px; width: 2px; height: 28px; margin-left: -1px;
    background: #222; }
  .q-vas .tick.mid { top: 11px; height: 48px; }
  .q-vas .mark { position: absolute; top: 5px; width: 30px; height: 60px; margin-left: -15px;
    border-radius: 6px; background: #1746d1; border: 3px solid #000; box-sizing: border-box;
    display: none; }
  .q-ends { display: flex; justify-content: space-between; font-size: 19px;
    font-weight: 600; margin: 0 0 8px; }
  .q-choice { display: flex; flex-direction: column; gap: 10px; margin: 16px 0; }
  .q-choice button { text-align: left; font-size: 22px; padding: 14px 18px; border: 2px solid #333;
    border-radius: 8px; background: #fff; cursor: pointer; }
  .q-choice kbd, .q-likert kbd { font: inherit; opacity: .6; margin-right: 10px; }
  .q-textbox { width: 100%; box-sizing: border-box; min-height: 7em; font: 20px system-ui,
    sans-serif; padding: 10px; border: 2px solid #333; border-radius: 8px; user-select: text; }
  .q-error { min-height: 1.2em; font-size: 19px; color: #b3001b; font-weight: 600;
    margin-top: 6px; }
  .q-foot { display: flex; align-items: center; justify-content: flex-end; gap: 18px;
    margin-top: 6px; }
  .q-foot .why { font-size: 17px; color: #555; }
  .q-next { font-size: 24px; padding: 12px 40px; border-radius: 8px; border: 2px solid #000;
    background: #1746d1; color: #fff; cursor: pointer; }
  .q-next:disabled { background: #c9ced6; color: #5b6470; border-color: #8a929c;
    cursor: not-allowed; }
  `;
  const style = document.createElement("style");
  style.textContent = css;
  document.head.appendChild(style);

  const el = (id) => document.getElementById(id);
  let shown = null; // {step, n, item}
  let value = null;
  let waiting = false;
  let sendFn = null;
  let nextBtn = null, whyLine = null, errLine = null, redraw = () => {};

  function h(tag, cls, text) {
    const e = document.createElement(tag);
    if (cls) e.className = cls;
    if (text !== undefined) e.textContent = text;
    return e;
  }

  function answered() {
    return value !== null && value !== "" && !(typeof value === "string" && !value.trim());
  }

  function update() {
    const item = shown.item;
    const ok = answered() || !item.required;
    nextBtn.disabled = waiting || !ok;
    whyLine.textContent = waiting ? "Saving…" : ok ? "" :
      item.type === "slider" ? "Click on the line to answer." : "Choose an answer to go on.";
    redraw();
  }

  function submit() {
    if (!shown || nextBtn.disabled) return;
    waiting = true;
    const v = typeof value === "string" ? value.trim() : value;
    sendFn({ type: "answer", step: shown.step, item: shown.item.id, value: v === "" ? null : v });
    update();
  }

  function likert(box, item) {
    const row = h("div", "q-likert");
    const buttons = [];
    for (let i = 1; i <= item.points; i++) {
      const b = h("button", "", String(i));
      b.type = "button";
      b.setAttribute("role", "radio");
      b.setAttribute("aria-label", String(i));
      b.addEventListener("click", () => { value = i; update(); });
      buttons.push(b);
      row.appendChild(b);
    }
    box.appendChild(row);
    const labels = h("div", item.labels.length === item.points ? "q-labels" : "q-labels ends");
    item.labels.forEach((t) => labels.appendChild(h("span", "", t)));
    box.appendChild(labels);
    redraw = () => buttons.forEach((b, i) => {
      b.className = value === i + 1 ? "on" : "";
      b.setAttribute("aria-checked", value === i + 1 ? "true" : "false");
    });
    return (k) => { if (k >= 1 && k <= item.points) { value = k; update(); return true; } };
  }

  function choice(box, item) {
    const col = h("div", "q-choice");
    const buttons = item.options.map((opt, i) => {
      const b = h("button");
      b.type = "button";
      if (item.options.length <= 9) b.appendChild(h("kbd", "", String(i + 1)));
      b.appendChild(document.createTextNode(opt));
      b.addEventListener("click", () => { value = opt; update(); });
      col.appendChild(b);
      return b;
    });
    box.appendChild(col);
    redraw = () => buttons.forEach((b, i) => { b.className = value === item.options[i] ? "on" : ""; });
    return (k) => {
      if (k >= 1 && k <= item.options.length) { value = item.options[k - 1]; update(); return true; }
    };
  }

  function slider(box, item) {
    const lo = item.min, hi = item.max, step = item.step;
    const vas = h("div", "q-vas");
    vas.tabIndex = 0;
    vas.setAttribute("role", "slider");
    vas.setAttribute("aria-valuemin", String(lo));
    vas.setAttribute("aria-valuemax", String(hi));
    vas.appendChild(h("div", "line"));
    const n = Math.round((hi - lo) / step);
    const ticks = n <= 20 ? n : 10;
    for (let i = 0; i <= ticks; i++) {
      const t = h("div", "tick" + (2 * i === ticks ? " mid" : ""));
      t.style.left = (100 * i / ticks) + "%";
      vas.appendChild(t);
    }
    const mark = h("div", "mark");
    vas.appendChild(mark);
    box.appendChild(vas);
    const ends = h("div", "q-ends");
    ends.appendChild(h("span", "", item.low_label || ""));
    ends.appendChild(h("span", "", item.high_label || ""));
    box.appendChild(ends);
    const snap = (v) => Math.min(hi, Math.max(lo, lo + Math.round((v - lo) / step) * step));
    function at(ev) {
      const r = vas.getBoundingClientRect();
      const f = Math.min(1, Math.max(0, (ev.clientX - r.left) / r.width));
      value = snap(lo + f * (hi - lo));
      update();
    }
    let drag = false;
    vas.addEventListener("pointerdown", (ev) => {
      drag = true; vas.setPointerCapture(ev.pointerId); vas.focus(); at(ev);
    });
    vas.addEventListener("pointermove", (ev) => { if (drag) at(ev); });
    vas.addEventListener("pointerup", () => { drag = false; });
    redraw = () => {
      mark.style.display = value === null ? "none" : "block";
      if (value !== null) {
        mark.style.left = (100 * (value - lo) / (hi - lo)) + "%";
        vas.setAttribute("aria-valuenow", String(value));
      }
    };
    return (k, key) => {
      if (key === "ArrowLeft" || key === "ArrowRight") {
        const mid = snap((lo + hi) / 2);
        value = value === null ? mid : snap(value + (key === "ArrowRight" ? step : -step));
        update();
        return true;
      }
      if (key === "Home" || key === "End") { value = key === "Home" ? lo : hi; update(); return true; }
    };
  }

  function text(box, item) {
    const t = h("textarea", "q-textbox");
    t.maxLength = item.max_length;
    t.addEventListener("input", () => { value = t.value; update(); });
    box.appendChild(t);
    setTimeout(() => t.focus(), 0);
    redraw = () => {};
    return () => false;
  }

  let onKeyItem = () => false;

  function build(f) {
    const box = el("form");
    box.replaceChildren();
    value = null;
    waiting = false;
    const item = f.item;
    box.appendChild(h("div", "q-progress", f.progress));
    const bar = h("div", "q-bar");
    const fill = h("div");
    fill.style.width = (100 * (f.n - 1) / f.count) + "%";
    bar.appendChild(fill);
    box.appendChild(bar);
    box.appendChild(h("div", "q-text", item.text));
    if (item.hint) box.appendChild(h("div", "q-hint", item.hint));
    if (!item.required) box.appendChild(h("div", "q-req", "You may leave this one empty."));
    const make = { likert: likert, slider: slider, choice: choice, text: text }[item.type];
    onKeyItem = make ? make(box, item) : () => false;
    errLine = h("div", "q-error");
    box.appendChild(errLine);
    const foot = h("div", "q-foot");
    whyLine = h("span", "why");
    nextBtn = h("button", "q-next", f.next);
    nextBtn.type = "button";
    nextBtn.id = "q-next";
    nextBtn.addEventListener("click", submit);
    foot.appendChild(whyLine);
    foot.appendChild(nextBtn);
    box.appendChild(foot);
  }

  window.hitlForm = {
    show(f, send) {
      sendFn = send;
      el("card").classList.add("asking");
      el("screen").className = "asking";
      el("s-big").style.display = "none";
      el("s-button").style.display = "none";
      el("s-text").style.display = f.n === 1 && el("s-text").textContent ? "block" : "none";
      el("form").style.display = "block";
      if (!shown || shown.step !== f.step || shown.n !== f.n) {
        shown = { step: f.step, n: f.n, item: f.item };
        build(f);
      } else {
        waiting = false; // the same item again: the answer was refused
      }
      errLine.textContent = f.error || "";
      update();
    },
    hide() {
      shown = null;
      el("card").classList.remove("asking");
      el("screen").classList.remove("asking");
      el("s-text").style.display = "";
      el("form").style.display = "none";
      el("form").replaceChildren();
    },
  };

  // before the page's own keys (steering): while an item shows, its keys are the form's
  window.addEventListener("keydown", (ev) => {
    if (!shown) return;
    const typing = ev.target && ev.target.tagName === "TEXTAREA";
    if (ev.key === "Enter" && (!typing || ev.ctrlKey)) {
      ev.preventDefault(); ev.stopPropagation(); submit(); return;
    }
    if (typing) { ev.stopPropagation(); return; }
    const k = /^[1-9]$/.test(ev.key) ? Number(ev.key) : 0;
    if (onKeyItem(k, ev.key)) { ev.preventDefault(); }
    ev.stopPropagation();
  }, true);
  window.addEventListener("keyup", (ev) => { if (shown) ev.stopPropagation(); }, true);
})();
