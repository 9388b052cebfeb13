// The dashboard's pages: each polls its JSON data (with the version it has, so an
// unchanged page costs one small answer) and draws it with Plotly. Text from the
// database (group names, settings, notes) only ever goes into the page as text
// (textContent), never as HTML.
"use strict";

const dashboard = (() => {
  const body = () => document.body;
  let version = null;
  let data = null;
  let timer = null;

  // ---------------------------------------------------------------- small helpers
  function el(tag, text, attrs) {
    const node = document.createElement(tag);
    if (text !== undefined && text !== null) node.textContent = String(text);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    return node;
  }
  function link(text, href) {
    return el("a", text, { href: href });
  }
  function fill(tbody, rows) {
    tbody.replaceChildren(...rows);
  }
  function row(cells) {
    const tr = el("tr");
    for (const c of cells) {
      const td = el("td");
      if (c instanceof Node) td.appendChild(c);
      else td.textContent = c === null || c === undefined ? "-" : String(c);
      tr.appendChild(td);
    }
    return tr;
  }
  function num(v, digits) {
    if (v === null || v === undefined) return "-";
    return v.toLocaleString("en-US", { maximumFractionDigits: digits ?? 1, minimumFractionDigits: digits ?? 1 });
  }
  function duration(s) {
    if (s === null || s === undefined) return "-";
    if (s < 90) return `${Math.round(s)} s`;
    if (s < 5400) return `${Math.round(s / 60)} min`;
    return `${(s / 3600).toFixed(1)} h`;
  }
  function groupHref(db, name) {
    return `/db/${encodeURIComponent(db)}/group?name=${encodeURIComponent(name)}`;
  }
  function setStatus(text, bad) {
    const s = document.getElementById("status");
    s.textContent = text;
    s.classList.toggle("bad", Boolean(bad));
  }
  function note(id, text) {
    const node = document.getElementById(id);
    node.hidden = !text;
    node.textContent = text || "";
  }
  function api() {
    return body().dataset.api;
  }
  function withParams(url, params) {
    const u = new URL(url, window.location.origin);
    for (const [k, v] of Object.entries(params)) if (v !== null && v !== undefined) u.searchParams.set(k, v);
    return u.pathname + u.search;
  }

  // ---------------------------------------------------------------- polling
  async function poll(force) {
    const params = { x: clockParam() };
    if (!force && version !== null) params.since = version;
    try {
      const answer = await fetch(withParams(api(), params), { headers: { Accept: "application/json" } });
      const json = await answer.json();
      if (!answer.ok) {
        setStatus(json.error || `error ${answer.status}`, true);
        return;
      }
      if (!json.unchanged) {
        version = json.version;
        data = json;
        draw();
        body().dataset.renders = String(Number(body().dataset.renders || 0) + 1);
        if (window.drawnAt === undefined) window.drawnAt = performance.now(); // ms since the page began
      }
      setStatus(`live · checked ${new Date().toLocaleTimeString()}`);
      body().dataset.ready = "1";
    } catch (err) {
      setStatus(`cannot reach the dashboard (${err})`, true);
    }
  }
  function clockParam() {
    const c = document.getElementById("clock");
    return c && c.value ? c.value : null;
  }
  function start() {
    const page = body().dataset.page;
    if (page === "runs") body().dataset.api = "/api/runs";
    const clock = document.getElementById("clock");
    if (clock) clock.addEventListener("change", () => poll(true));
    const seeds = document.getElementById("seeds");
    if (seeds) seeds.addEventListener("change", draw);
    const filters = document.getElementById("filters");
    if (filters) filters.addEventListener("change", draw);
    poll(true);
    timer = setInterval(() => poll(false), Number(body().dataset.pollMs || 2000));
  }
  function draw() {
    if (data === null) return;
    const page = body().dataset.page;
    if (page === "runs") drawRuns();
    else if (page === "run") drawRun();
    else if (page === "figure") drawFigure();
    else if (page === "tuning") drawTuning();
  }

  // ---------------------------------------------------------------- the runs page
  function options(select, values) {
    const chosen = select.value;
    const kept = [select.options[0]];
    for (const v of values) kept.push(el("option", v, { value: v }));
    select.replaceChildren(...kept);
    select.value = values.includes(chosen) ? chosen : "";
  }
  function drawRuns() {
    const form = document.getElementById("filters");
    const keys = { env: "env", algo: "algo", group: "group", status: "status" };
    for (const [name, key] of Object.entries(keys)) {
      const values = [...new Set(data.runs.map((r) => r[key]).filter((v) => v !== null))].sort();
      options(form.elements[name], values);
    }
    const wanted = Object.fromEntries(Object.keys(keys).map((k) => [k, form.elements[k].value]));
    const shown = data.runs.filter((r) => Object.entries(wanted).every(([k, v]) => !v || r[k] === v));
    const label = Object.fromEntries(data.databases.map((d) => [d.key, d.label]));
    fill(
      document.querySelector("#runs tbody"),
      shown.map((r) => {
        const tr = row([
          label[r.db],
          link(r.id, `/db/${encodeURIComponent(r.db)}/run/${r.id}`),
          r.env, r.algo, r.seed, r.agents,
          r.group ? link(r.group, groupHref(r.db, r.group)) : "-",
          r.status,
          `${num(100 * (r.progress || 0), 0)}% of ${r.budget.toLocaleString("en-US")}`,
          r.rate === null ? "-" : num(r.rate, 0),
          duration(r.left_s),
          num(r.final_return), num(r.best_return), r.started_at,
        ]);
        tr.className = `status-${r.status}`;
        tr.dataset.run = `${r.db}/${r.id}`;
        return tr;
      }),
    );
    document.getElementById("shown").textContent = `${shown.length} of ${data.runs.length} runs`;
    document.getElementById("groups-section").hidden = data.groups.length === 0;
    fill(
      document.querySelector("#groups tbody"),
      data.groups.map((g) =>
        row([link(g.name, groupHref(g.db, g.name)), label[g.db], g.envs.join(", "), g.runs, g.finished, g.running]),
      ),
    );
    document.getElementById("studies-section").hidden = data.studies.length === 0;
    fill(
      document.querySelector("#studies tbody"),
      data.studies.map((s) =>
        row([link(s.name, `/study/${encodeURIComponent(s.key)}`), s.path, link("tuning", `/study/${encodeURIComponent(s.key)}/tuning`)]),
      ),
    );
  }

  // ---------------------------------------------------------------- one run
  const AGENT_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"];
  const CLOCK_TITLES = {
    env_steps: "environment steps (all agents)",
    agent_steps: "steps per agent (env steps / agents)",
    wall: "wall time (s)",
  };
  function layout(title, x, y, extra) {
    return Object.assign(
      {
        title: { text: title, font: { size: 14 } },
        xaxis: { title: { text: CLOCK_TITLES[x] || x } },
        yaxis: { title: { text: y } },
        margin: { l: 60, r: 20, t: 40, b: 50 },
        legend: { orientation: "h", y: -0.25 },
        hovermode: "closest",
      },
      extra || {},
    );
  }
  function hline(y, colour, text) {
    return {
      type: "line", xref: "paper", x0: 0, x1: 1, y0: y, y1: y,
      line: { color: colour, dash: "dot", width: 1.2 }, label: { text: text, textposition: "start", font: { size: 10, color: colour } },
    };
  }
  function drawRun() {
    const r = data.run;
    const x = clockParam() || "env_steps";
    document.getElementById("title").textContent = `run ${r.id}: ${r.algo} on ${r.env}, seed ${r.seed}`;
    const parts = [
      `status ${r.status}`,
      `${r.env_steps.toLocaleString("en-US")} of ${r.budget.toLocaleString("en-US")} env steps`,
      `${data.episodes.env_steps.length} episodes`,
      `${data.evals.env_steps.length} evaluations`,
      r.agents > 1 ? `${r.agents} agents` : null,
      r.group ? `group ${r.group}` : null,
      data.pack ? `pack ${data.pack}` : null,
      r.rate ? `${num(r.rate, 0)} env steps/s, ${duration(r.left_s)} left` : null,
    ];
    document.getElementById("summary").textContent = parts.filter(Boolean).join(" · ");
    body().dataset.episodes = String(data.episodes.env_steps.length);
    note("message", data.message);
    document.getElementById("frames").hidden = !data.frames;
    document.getElementById("config").textContent = JSON.stringify(data.config, null, 2);
    const ep = data.episodes;
    const traces = [];
    data.agents.forEach((returns, i) => {
      traces.push({ x: ep[x], y: returns, name: `agent ${i} (training)`, mode: "lines", line: { width: 1, color: AGENT_COLOURS[i % 8] }, opacity: 0.55 });
    });
    if (data.agents.length === 0) {
      traces.push({ x: ep[x], y: ep.return, name: "training episode return", mode: "lines", line: { width: 1, color: "#888" } });
    } else {
      traces.push({ x: ep[x], y: ep.return, name: "selected agent (training)", mode: "markers", marker: { size: 4, color: "#222" } });
    }
    traces.push({
      x: data.evals[x], y: data.evals.mean, name: "evaluation return (deterministic)", mode: "lines+markers",
      line: { width: 2.5, color: "#d62728" }, error_y: { type: "data", array: data.evals.std, visible: true, thickness: 1 },
    });
    const shapes = data.threshold === null ? [] : [hline(data.threshold, "#d62728", `threshold ${data.threshold}`)];
    Plotly.react("returns", traces, layout("returns", x, "return", { shapes: shapes }), { responsive: true });
    const selected = document.getElementById("selected");
    selected.hidden = data.agents.length === 0;
    if (!selected.hidden) {
      Plotly.react("selected", [{ x: ep[x], y: ep.selected, mode: "markers", marker: { size: 5 }, name: "selected agent" }],
        layout("the selected agent, each episode", x, "agent", { yaxis: { title: { text: "agent" }, dtick: 1 } }), { responsive: true });
    }
    const noise = document.getElementById("noise");
    const hasSigma = ep.sigma.some((v) => v !== null);
    noise.hidden = !hasSigma;
    if (hasSigma) {
      const lines = [
        { x: ep[x], y: ep.sigma, name: "sigma (parameter noise std)", mode: "lines", line: { color: "#1f77b4" } },
        { x: ep[x], y: ep.distance, name: "distance d(pi, pi~)", mode: "lines", yaxis: "y2", line: { color: "#ff7f0e" } },
      ];
      const extra = {
        yaxis: { title: { text: "sigma" } },
        yaxis2: { title: { text: "distance d" }, overlaying: "y", side: "right" },
        shapes: data.delta === null ? [] : [Object.assign(hline(data.delta, "#555", `delta ${data.delta}`), { yref: "y2" })],
      };
      Plotly.react("noise", lines, layout("adaptive parameter noise", x, "sigma", extra), { responsive: true });
    }
  }

  // ---------------------------------------------------------------- a group or a study
  function drawFigure() {
    const clock = document.getElementById("clock");
    if (clock.options.length === 0) {
      for (const c of data.clocks) clock.appendChild(el("option", CLOCK_TITLES[c] || c, { value: c }));
      clock.value = data.clock;
    }
    document.getElementById("title").textContent = data.title;
    const counts = data.kind === "group" ? `${data.runs} runs, ${data.finished} finished, ${data.running} running · ` : "";
    document.getElementById("summary").textContent = `${counts}database ${data.db}`;
    const tuning = document.getElementById("tuning");
    if (data.tuning) {
      tuning.hidden = false;
      tuning.href = body().dataset.tuning;
    }
    note("message", data.message);
    const seeds = document.getElementById("seeds").checked;
    const holder = document.getElementById("panels");
    const wanted = data.panels.map((p, i) => `panel-${i}`);
    while (holder.children.length > wanted.length) holder.lastChild.remove();
    data.panels.forEach((panel, i) => {
      let div = document.getElementById(wanted[i]);
      if (!div) {
        div = el("div", null, { id: wanted[i], class: "chart panel" });
        holder.appendChild(div);
      }
      Plotly.react(div, panelTraces(panel, seeds), panelLayout(panel), { responsive: true });
    });
    body().dataset.panels = String(data.panels.length);
    drawTables();
  }
  function panelTraces(panel, seeds) {
    const traces = [];
    for (const line of panel.lines) {
      const group = line.label;
      if (line.low.length) {
        traces.push({ x: line.x, y: line.high, mode: "lines", line: { width: 0 }, hoverinfo: "skip", showlegend: false, legendgroup: group, connectgaps: false });
        traces.push({
          x: line.x, y: line.low, mode: "lines", line: { width: 0 }, fill: "tonexty", fillcolor: fade(line.colour, 0.2),
          hoverinfo: "skip", showlegend: false, legendgroup: group, connectgaps: false, name: `${group} 95% band`,
        });
      }
      const n = Math.max(...line.runs, 0);
      traces.push({
        x: line.x, y: line.mean, mode: "lines", name: `${line.label} (${n} seed${n === 1 ? "" : "s"})`, legendgroup: group,
        line: { color: line.colour, dash: line.dash, width: 2 }, customdata: line.runs,
        hovertemplate: "%{y:.1f} (mean of %{customdata} seeds)<extra>%{fullData.name}</extra>",
      });
      if (seeds) {
        for (const s of line.seeds) {
          traces.push({
            x: s.x, y: s.y, mode: "lines", name: `seed ${s.seed} (run ${s.run})`, legendgroup: group, showlegend: false,
            line: { color: line.colour, width: 0.8 }, opacity: 0.35, hovertemplate: `seed ${s.seed}, run ${s.run}: %{y:.1f}<extra></extra>`,
          });
        }
      }
    }
    if (panel.mark) {
      traces.push({ x: [panel.mark.x], y: [panel.mark.y], mode: "markers", name: data.mark_label || "reference point", marker: { symbol: "star", size: 14, color: "#000" } });
    }
    return traces;
  }
  function panelLayout(panel) {
    const shapes = panel.threshold === null ? [] : [hline(panel.threshold, "#d62728", `threshold ${panel.threshold}`)];
    return layout(panel.env, data.clock, "evaluation return (deterministic)", { shapes: shapes, height: 420 });
  }
  function fade(hex, alpha) {
    const v = parseInt(hex.slice(1), 16);
    return `rgba(${(v >> 16) & 255}, ${(v >> 8) & 255}, ${v & 255}, ${alpha})`;
  }
  function drawTables() {
    const holder = document.getElementById("tables");
    holder.replaceChildren();
    for (const t of data.tables) {
      const title = el("h2", t.title);
      if (t.provisional) {
        title.appendChild(el("span", `provisional: ${t.finished} of ${t.total} runs finished`, { class: "badge" }));
      }
      holder.appendChild(title);
      const table = el("table", null, { class: "comparison" });
      const head = el("tr");
      for (const c of t.columns) head.appendChild(el("th", c));
      table.appendChild(el("thead")).appendChild(head);
      const tbody = el("tbody");
      fill(tbody, t.rows.map((r) => row(r.cells)));
      table.appendChild(tbody);
      holder.appendChild(table);
      if (t.note) holder.appendChild(el("p", t.note, { class: "note" }));
    }
    note("table-note", data.table_note);
  }

  // ---------------------------------------------------------------- tuning
  function drawTuning() {
    document.getElementById("title").textContent = `tuning of study ${data.study}`;
    document.getElementById("summary").textContent =
      `score: ${data.score.replace("_", " ")} of the evaluation returns, mean over tuning seeds ${data.seeds.join(", ")}`;
    const optuna = document.getElementById("optuna");
    optuna.hidden = !data.optuna;
    if (data.optuna) document.getElementById("optuna-command").textContent = `optuna-dashboard sqlite:///${data.optuna}`;
    note("message", data.message);
    fill(
      document.querySelector("#trials tbody"),
      data.trials.map((t) => {
        const tr = row([t.env, t.method, t.settings, t.state, t.seeds, num(t.score), t.chosen ? "chosen" : "", t.group]);
        if (t.chosen) tr.className = "chosen";
        return tr;
      }),
    );
  }

  return { start: start, poll: poll };
})();
