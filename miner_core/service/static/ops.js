// Live run progress on the ops page and a run's page, without a page reload (no dependencies).
// The ops page: <tbody id="active-runs"> is re-rendered every POLL_MS from /api/runs?status=running|queued, and
// the status and duration of the recent runs' rows (<tr data-run=NAME>) follow. A run page: <table id="stages"
// data-run=NAME> follows /api/runs/NAME while the run is queued or running.
(function () {
  "use strict";
  const POLL_MS = 2000;

  function text(tag, value, cls) {
    const el = document.createElement(tag);
    el.textContent = value == null ? "" : String(value);
    if (cls) el.className = cls;
    return el;
  }

  function seconds(s) {
    if (s == null) return "";
    if (s < 90) return s.toFixed(0) + " s";
    if (s < 5400) return (s / 60).toFixed(1) + " min";
    return (s / 3600).toFixed(1) + " h";
  }

  function ago(iso) {
    if (!iso) return "never";
    return seconds(Math.max(0, (Date.now() - Date.parse(iso)) / 1000)) + " ago";
  }

  function stageLine(st) {
    const of = st.total == null ? "" : "/" + st.total;
    const unit = st.unit ? " " + st.unit : "";
    const done = st.ended_at ? " in " + seconds(st.seconds) : " …";
    return st.stage + " " + (st.done == null ? 0 : st.done) + of + unit + done;
  }

  function progressCell(run) {
    const td = document.createElement("td");
    td.className = "progress";
    const cur = run.stages.find(function (st) { return st.stage === run.stage; });
    if (cur && cur.total) {
      const bar = document.createElement("progress");
      bar.max = cur.total;
      bar.value = cur.done || 0;
      td.appendChild(bar);
    }
    run.stages.forEach(function (st) { td.appendChild(text("div", stageLine(st), "stage " + st.stage)); });
    return td;
  }

  function pill(status) { return text("span", status, "pill " + status); }

  function activeRow(run) {
    const tr = document.createElement("tr");
    tr.dataset.run = run.name;
    const a = text("a", run.name);
    a.href = "/runs/" + encodeURIComponent(run.name);
    const name = document.createElement("td");
    name.appendChild(a);
    tr.appendChild(name);
    tr.appendChild(text("td", run.prompt || run.source_kind));
    const st = document.createElement("td");
    st.appendChild(pill(run.status));
    tr.appendChild(st);
    tr.appendChild(text("td", run.stage || "", "current-stage"));
    tr.appendChild(progressCell(run));
    tr.appendChild(text("td", seconds(run.duration_s), "duration"));
    tr.appendChild(text("td", ago(run.heartbeat_at), "heartbeat"));
    return tr;
  }

  function getJSON(url) {
    return fetch(url, { headers: { Accept: "application/json" } }).then(function (r) {
      if (!r.ok) throw new Error(url + ": HTTP " + r.status);
      return r.json();
    });
  }

  function pollOps(tbody) {
    Promise.all([getJSON("/api/runs?status=running&limit=50"), getJSON("/api/runs?status=queued&limit=50"),
                 getJSON("/api/runs?limit=50")])
      .then(function (pages) {
        const active = pages[0].items.concat(pages[1].items);
        tbody.replaceChildren.apply(tbody, active.length ? active.map(activeRow) : [emptyRow()]);
        pages[2].items.forEach(function (run) {
          const row = document.querySelector('table.runs tr[data-run="' + CSS.escape(run.name) + '"]');
          if (!row) return;
          const cell = row.querySelector("td.status");
          if (cell && cell.dataset.status !== run.status) {
            cell.dataset.status = run.status;
            cell.replaceChildren(pill(run.status));
          }
          const dur = row.querySelector("td.duration");
          if (dur) dur.textContent = seconds(run.duration_s);
        });
        document.body.dataset.polled = String(Number(document.body.dataset.polled || 0) + 1);
      })
      .catch(function (e) { console.warn("ops refresh failed:", e); })
      .finally(function () { setTimeout(function () { pollOps(tbody); }, POLL_MS); });
  }

  function emptyRow() {
    const tr = document.createElement("tr");
    const td = text("td", "No run in progress.");
    td.colSpan = 7;
    tr.appendChild(td);
    return tr;
  }

  function pollRun(table) {
    const name = table.dataset.run;
    getJSON("/api/runs/" + encodeURIComponent(name) + "?skipped_limit=1")
      .then(function (run) {
        const body = table.querySelector("tbody");
        body.replaceChildren.apply(body, run.stages.map(function (st) {
          const tr = document.createElement("tr");
          tr.dataset.stage = st.stage;
          [st.stage, st.done, st.total, st.unit, seconds(st.seconds), st.rate == null ? "" : st.rate.toFixed(2)]
            .forEach(function (v) { tr.appendChild(text("td", v)); });
          return tr;
        }));
        const status = document.getElementById("run-status");
        if (status) status.replaceChildren(pill(run.status));
        const dur = document.getElementById("run-duration");
        if (dur) dur.textContent = seconds(run.duration_s);
        document.body.dataset.polled = String(Number(document.body.dataset.polled || 0) + 1);
        if (run.status === "running" || run.status === "queued") {
          setTimeout(function () { pollRun(table); }, POLL_MS);
        }
      })
      .catch(function (e) {
        console.warn("run refresh failed:", e);
        setTimeout(function () { pollRun(table); }, POLL_MS);
      });
  }

  const tbody = document.getElementById("active-runs");
  if (tbody) setTimeout(function () { pollOps(tbody); }, POLL_MS);
  const stages = document.getElementById("stages");
  if (stages && (stages.dataset.status === "running" || stages.dataset.status === "queued")) {
    setTimeout(function () { pollRun(stages); }, POLL_MS);
  }
})();
