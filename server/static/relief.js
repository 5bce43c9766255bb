// Live status page: listen on /v1/events and swap in fresh server-rendered fragments.
(function () {
  "use strict";
  const live = document.getElementById("live");
  const watch = document.body.dataset.watch;
  const pending = new Set();
  const generation = {};  // per fragment: only the newest request's answer is applied
  const capturing = new Map();  // part id -> its latest capture step or processing stage event
  let handovers = 0;  // progress events that re-render the panel (a part handed to the workers, or final)
  let timer = null;

  function swap(id, url) {
    const el = document.getElementById(id);
    if (!el) return Promise.resolve();
    const gen = (generation[id] = (generation[id] || 0) + 1);
    const seen = handovers;
    return fetch(url, { credentials: "same-origin" })
      .then((r) => (r.ok ? r.text() : Promise.reject(r.status)))
      .then((html) => {
        if (generation[id] !== gen) return;
        // a part was handed over or ended while this panel was rendered: it would show it as it was (its bar
        // moved back to an earlier stage after the part was done); the refresh that event asked for follows
        if (id === "progress" && handovers !== seen) return;
        el.innerHTML = html;
        if (id === "progress") capturing.forEach(moveBar);  // steps that arrived while it was in flight
      })
      .catch(() => {});
  }

  function refresh(what) {
    pending.add(what);
    if (timer) return;
    timer = setTimeout(() => {
      timer = null;
      const todo = Array.from(pending);
      pending.clear();
      for (const w of todo) {
        if (w === "station") { swap("station", "/ui/station"); swap("fault", "/ui/fault"); }
        if (w === "progress") swap("progress", "/ui/progress");
        if (w === "last") swap("last", "/ui/last" + (view ? "?view=" + encodeURIComponent(view) : "")).then(switcher);
        if (w === "inspections") swap("inspections", "/ui/inspections");
        if (w === "shift") swap("shift", "/ui/shift");
        if (w === "detail" && watch) swap("detail", "/ui/inspections/" + encodeURIComponent(watch));
      }
    }, 150);
  }

  // The same words as server/ui.py progress_text.
  function progressText(d) {
    if (d.stage === "capture") return "part " + d.part_id + ": capturing, frame " + d.done + "/" + d.total;
    if (d.step) return "part " + d.part_id + ": processing, " + d.step + " (stage " + (d.done + 1) + "/" + d.total + ")";
    return "part " + d.part_id + ": processing, handed to the workers";
  }

  // Capture steps, then processing stages: an event older than what a bar shows is not applied.
  function rank(d) { return d.stage === "capture" ? d.done : 10000 + d.done; }
  function moves(d) { return d.stage === "capture" || (d.stage === "processing" && !!d.step); }

  // Move a part's bar in place (capture step or processing stage); false when the panel has no bar for it (yet).
  function moveBar(d) {
    const box = document.getElementById("progress");
    const row = box && box.querySelector('[data-id="' + CSS.escape(d.id) + '"]');
    const bar = row && row.querySelector("progress");
    if (!bar || Number(row.dataset.rank || -1) > rank(d)) return false;
    row.dataset.rank = rank(d);
    row.className = "part-progress " + d.stage;
    bar.max = d.total;
    bar.value = d.done;
    bar.textContent = d.done + "/" + d.total;
    row.querySelector(".label").textContent = progressText(d);
    return true;
  }

  // A part's first capture step: add its row as server/ui.py progress_fragment renders it.
  function addBar(d) {
    const section = document.querySelector("#progress section.progress");
    if (!section) return false;
    const idle = section.querySelector(".idle");
    if (idle) idle.remove();
    const row = document.createElement("div");
    row.className = "part-progress capture";
    row.dataset.id = d.id;
    const label = document.createElement("span");
    label.className = "label";
    const bar = document.createElement("progress");
    bar.setAttribute("value", "0");
    row.append(label, bar);
    section.append(row);
    return moveBar(d);
  }

  // A capture step or processing stage moves the part's bar (adding it for a new part); the hand-over to
  // the workers and the end re-render the panel.
  function onProgress(ev) {
    let d;
    try { d = JSON.parse(ev.data); } catch (e) { return; }
    if (moves(d)) capturing.set(d.id, d); else capturing.delete(d.id);
    if (!moves(d)) { handovers += 1; refresh("progress"); return; }
    const box = document.getElementById("progress");
    const known = box && box.querySelector('[data-id="' + CSS.escape(d.id) + '"]');
    if (!(known ? moveBar(d) : addBar(d))) refresh("progress");
  }

  // The last part's view switcher: one view at a time, the choice kept across refreshes. The server renders
  // the chosen view and the others as inert <template>s (nothing fetched); a view is made from its template
  // the first time it is chosen.
  let view = null;
  function switcher() {
    const box = document.getElementById("last");
    if (!box) return;
    const buttons = box.querySelectorAll(".switcher button");
    if (!buttons.length) return;
    const keys = Array.from(buttons, (b) => b.dataset.view);
    const pressed = box.querySelector('.switcher button[aria-pressed="true"]');
    const shown = keys.includes(view) ? view : (pressed ? pressed.dataset.view : keys[0]);
    const views = box.querySelector(".large-views");
    if (views && !views.querySelector('figure[data-view="' + CSS.escape(shown) + '"]')) {
      const t = views.querySelector('template[data-view="' + CSS.escape(shown) + '"]');
      if (t) views.append(t.content.cloneNode(true));
    }
    const hint = box.querySelector(".zoom-hint");
    if (hint) hint.hidden = false;
    for (const b of buttons) b.setAttribute("aria-pressed", b.dataset.view === shown ? "true" : "false");
    for (const f of box.querySelectorAll(".large-views figure")) f.hidden = f.dataset.view !== shown;
  }
  // Click-to-zoom on a large view: 3x, centred where it was clicked, with the full image (the page shows a
  // display-size preview); a second click zooms out.
  document.addEventListener("click", (ev) => {
    const canvas = ev.target.closest && ev.target.closest("#last .large-views .canvas");
    if (!canvas) return;
    ev.preventDefault();  // the link to the full image is for pages without JavaScript
    const frame = canvas.parentElement;
    const r = canvas.getBoundingClientRect();
    const fx = (ev.clientX - r.left) / r.width, fy = (ev.clientY - r.top) / r.height;
    const zoomed = frame.classList.toggle("zoomed");
    const img = canvas.querySelector("img");
    if (zoomed && img && img.dataset.full && img.getAttribute("src") !== img.dataset.full) img.src = img.dataset.full;
    if (zoomed) {
      frame.scrollLeft = fx * canvas.offsetWidth - frame.clientWidth / 2;
      frame.scrollTop = fy * canvas.offsetHeight - frame.clientHeight / 2;
    }
  });
  document.addEventListener("click", (ev) => {
    const b = ev.target.closest && ev.target.closest("#last .switcher button");
    if (!b) return;
    ev.preventDefault();  // without JavaScript the switcher is a GET form: /?view=KEY
    view = b.dataset.view;
    switcher();
  });
  switcher();

  // The list's inline thumbnails arrive inside <noscript> in the whole page (server/ui.py inspections_fragment):
  // with JavaScript on, the parser keeps them as text, so the first load decodes none of them (the list is
  // below the fold); they are put in place right after the load event. Fragments fetched later carry plain <img>s.
  function thumbnails() {
    for (const ns of document.querySelectorAll("#inspections noscript.thumb")) {
      const t = document.createElement("template");
      t.innerHTML = ns.textContent;
      ns.replaceWith(t.content);
    }
  }
  if (document.readyState === "complete") thumbnails();
  else window.addEventListener("load", () => setTimeout(thumbnails, 0));

  // EventSource reconnects by itself (after the server's retry: delay) and sends
  // Last-Event-ID, so the server replays what was missed or sends resync; on every
  // (re)open the fragments are fetched again, which covers a daemon restart.
  // The first connection resumes after the event the page was rendered at (?after=), so the
  // server-rendered panels are current and nothing is re-fetched; every later (re)open re-fetches.
  function connect() {
    const at = document.body.dataset.eventId;
    const es = new EventSource("/v1/events" + (at ? "?after=" + encodeURIComponent(at) : ""));
    const all = () => { for (const w of ["progress", "last", "shift", "station", "inspections", "detail"]) refresh(w); };
    let opened = !at;
    es.onopen = () => { live.className = "live on"; if (opened) all(); opened = true; };
    es.onerror = () => { live.className = "live off"; };
    es.addEventListener("station", () => refresh("station"));
    es.addEventListener("devices", () => refresh("station"));
    es.addEventListener("progress", onProgress);
    es.addEventListener("resync", all);
    es.addEventListener("shift", () => { refresh("shift"); refresh("station"); });
    es.addEventListener("inspection", (ev) => {
      let d = {};
      try { d = JSON.parse(ev.data); } catch (e) { /* ignore */ }
      refresh("station");
      refresh("inspections");
      refresh("last");
      if (["done", "failed", "deleted"].includes(d.state)) refresh("shift");
      if (watch && d.id === watch) refresh("detail");
    });
  }
  connect();
})();
