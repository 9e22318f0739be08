// railwim station pages: kept up to date by short polling of the station's own JSON
// routes. Nothing from the data is ever written as HTML: only text and attributes.
(function () {
  "use strict";
  const mode = document.body.dataset.refresh;
  document.body.dataset.script = "on";
  const get = (url) =>
    fetch(url, { headers: { Accept: "application/json" } }).then((r) =>
      r.ok ? r.json() : Promise.reject(new Error(url + ": " + r.status))
    );
  const set = (key, text) => {
    const el = document.querySelector('[data-status="' + key + '"]');
    if (el) el.textContent = text;
  };
  const pad = (n) => String(n).padStart(2, "0");
  const uptime = (s) => {
    s = Math.max(0, Math.floor(s));
    return Math.floor(s / 86400) + "d " + pad(Math.floor(s / 3600) % 24) + ":" +
      pad(Math.floor(s / 60) % 60) + ":" + pad(s % 60);
  };
  const utc = (ns) => new Date(Math.floor(ns / 1e6)).toISOString().replace(/\.\d+Z$/, "Z");
  const list = (v) => (v.length ? v.join(", ") : "none");
  // Each poll that answers marks the page live (data-live on the body).
  const poll = (ms, f) => {
    const run = () =>
      f().then(
        () => { document.body.dataset.live = "on"; },
        () => { document.body.dataset.live = "off"; }
      );
    run();
    setInterval(run, ms);
  };

  if (mode === "status") {
    poll(2000, () =>
      get("/status").then((st) => {
        set("uptime", uptime(st.uptime_s));
        set("time", utc(st.time_ns));
        set("passes", String(st.passes_total));
        set("alarms", String(st.alarms_total));
        set("open", String(st.open_passes));
        set("peers", list(st.zenoh.peers));
        set("routers", list(st.zenoh.routers));
        for (const c of st.channels) {
          for (const el of document.querySelectorAll("[data-channel]")) {
            if (el.dataset.channel === c.key) {
              el.textContent = c.health;
              el.className = "health " + c.health;
            }
          }
        }
      })
    );
  }
  // A new pass or alarm: the page is rendered again by the station.
  const reloadOnNew = (box, url, key) => {
    const el = document.getElementById(box);
    if (!el) return;
    poll(3000, () =>
      get(url).then((items) => {
        const newest = items.length ? key(items[0]) : "";
        if (newest !== el.dataset.newest) location.reload();
      })
    );
  };
  if (mode === "passes") reloadOnNew("passes", "/passes?limit=1", (p) => p.pass_id);
  if (mode === "alarms") {
    // By pass: a time in ns is beyond a JavaScript number's exact integers.
    reloadOnNew("alarms", "/alarms?limit=1", (a) => a.pass_id);
  }
})();
