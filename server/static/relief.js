// Live status page: listen on /v1/events and swap in fresh server-rendered fragments.
(function () {
  "use strict";
  const live = document.getElementById("live");
  const watch = document.body.dataset.watch;
  const pending = new Set();
  let timer = null;

  function swap(id, url) {
    const el = document.getElementById(id);
    if (!el) return Promise.resolve();
    return fetch(url, { credentials: "same-origin" })
      .then((r) => (r.ok ? r.text() : Promise.reject(r.status)))
      .then((html) => { el.innerHTML = html; })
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
        if (w === "station") swap("station", "/ui/station");
        if (w === "inspections") swap("inspections", "/ui/inspections");
        if (w === "detail" && watch) swap("detail", "/ui/inspections/" + encodeURIComponent(watch));
      }
    }, 150);
  }

  function connect() {
    const es = new EventSource("/v1/events");
    es.onopen = () => { live.className = "live on"; refresh("station"); refresh("inspections"); };
    es.onerror = () => { live.className = "live off"; };
    es.addEventListener("station", () => refresh("station"));
    es.addEventListener("devices", () => refresh("station"));
    es.addEventListener("resync", () => { refresh("station"); refresh("inspections"); refresh("detail"); });
    es.addEventListener("inspection", (ev) => {
      refresh("station");
      refresh("inspections");
      try { if (watch && JSON.parse(ev.data).id === watch) refresh("detail"); } catch (e) { /* ignore */ }
    });
  }
  connect();
})();
