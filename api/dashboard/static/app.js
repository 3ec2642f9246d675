// WANDA dashboard: a single page over the /v1 API. No framework, no build step.
//
// Safety rules this file keeps: every string from the API reaches the page through textContent or a
// vetted attribute (never as markup); links and media take only http(s) URLs; the key lives in
// sessionStorage only and every view is torn down on logout, so nothing of one login is shown to the next.
"use strict";

(() => {
  const KEY_SLOT = "wanda.apiKey";
  const LIST_POLL_MS = 2000;
  const JOB_POLL_MS = 1000;
  const FINISHED_POLL_MS = 5000;
  const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
  const MAX_IMAGE_PREVIEWS = 12;
  const MAX_VIDEO_PREVIEWS = 4;

  // A new generation starts on every route change and logout: async work of an older one is dropped.
  const state = { gen: 0, timer: null, artifactSig: null, cancelArmedUntil: 0, stageNodes: null, overall: null };
  const $ = (id) => document.getElementById(id);

  // ------------------------------------------------------------------------------------------ helpers

  function el(tag, props, ...children) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(props || {})) {
      if (v === null || v === undefined || v === false) continue;
      if (k === "text") node.textContent = String(v);
      else if (k === "className") node.className = v;
      else node.setAttribute(k, String(v));
    }
    for (const child of children) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  function show(node, visible) {
    node.hidden = !visible;
  }

  function setText(node, text) {
    node.textContent = text === null || text === undefined ? "" : String(text);
  }

  function safeUrl(url) {
    if (typeof url !== "string" || !url) return null;
    try {
      const parsed = new URL(url, window.location.href);
      return parsed.protocol === "http:" || parsed.protocol === "https:" ? parsed.href : null;
    } catch (_) {
      return null;
    }
  }

  function parseTime(iso) {
    if (typeof iso !== "string" || !iso) return null;
    // Python writes microseconds and may omit the zone; JavaScript wants milliseconds and a zone.
    let s = iso.replace(/(\.\d{3})\d+/, "$1");
    if (!/(Z|[+-]\d\d:?\d\d)$/.test(s)) s += "Z";
    const t = Date.parse(s);
    return Number.isFinite(t) ? t : null;
  }

  function fmtDuration(seconds) {
    if (seconds === null || !Number.isFinite(seconds)) return "—";
    const s = Math.max(0, Math.round(seconds));
    if (s < 60) return `${s} s`;
    if (s < 3600) return `${Math.floor(s / 60)} min ${s % 60} s`;
    if (s < 86400) return `${Math.floor(s / 3600)} h ${Math.floor((s % 3600) / 60)} min`;
    return `${Math.floor(s / 86400)} d ${Math.floor((s % 86400) / 3600)} h`;
  }

  function fmtAge(iso) {
    const t = parseTime(iso);
    return t === null ? "—" : `${fmtDuration((Date.now() - t) / 1000)} ago`;
  }

  function fmtNumber(x) {
    if (typeof x !== "number" || !Number.isFinite(x)) return "—";
    if (x === 0) return "0";
    return Math.abs(x) >= 100 ? x.toFixed(0) : String(Number(x.toPrecision(3)));
  }

  function fmtBytes(n) {
    if (typeof n !== "number" || !Number.isFinite(n)) return "—";
    const units = ["B", "KiB", "MiB", "GiB", "TiB"];
    let i = 0;
    let v = n;
    while (v >= 1024 && i < units.length - 1) {
      v /= 1024;
      i += 1;
    }
    return i === 0 ? `${v} B` : `${v.toFixed(1)} ${units[i]}`;
  }

  function baseName(name) {
    return String(name || "").split("/").pop();
  }

  function badge(status) {
    const known = ["queued", "pending", "running", "succeeded", "failed", "cancelled"];
    const cls = known.includes(status) ? status : "unknown";
    return el("span", { className: `badge badge-${cls}`, text: status || "unknown" });
  }

  function setBadge(node, status, extra) {
    const known = ["queued", "pending", "running", "succeeded", "failed", "cancelled"];
    node.className = `badge badge-${known.includes(status) ? status : "unknown"}`;
    setText(node, extra ? `${status} · ${extra}` : status);
  }

  // A stacked bar: succeeded share (and failed share) of ``max``; the value is in aria-valuenow.
  function bar(done, failed, max, label) {
    const node = el("div", { className: "bar", role: "progressbar", "aria-label": label, "aria-valuemin": 0 },
      el("span", { className: "bar-done" }), el("span", { className: "bar-failed" }));
    updateBar(node, done, failed, max);
    return node;
  }

  // Updates in place, so the width change animates instead of the bar being redrawn from scratch.
  function updateBar(node, done, failed, max) {
    const total = max > 0 ? max : 0;
    const pct = (n) => (total > 0 ? Math.min(100, (100 * n) / total) : 0);
    node.setAttribute("aria-valuemax", String(total));
    node.setAttribute("aria-valuenow", String(done));
    node.setAttribute("data-failed", String(failed));
    node.children[0].style.width = `${pct(done)}%`;
    node.children[1].style.width = `${pct(failed)}%`;
  }

  // -------------------------------------------------------------------------------------------- API

  class ApiError extends Error {
    constructor(status, message) {
      super(message);
      this.status = status;
    }
  }

  function messageOf(status, body) {
    if (body && Array.isArray(body.errors) && body.errors.length) {
      return body.errors
        .map((e) => [e.problem, e.hint].filter((s) => typeof s === "string" && s).join(" — "))
        .join("; ");
    }
    if (body && typeof body.detail === "string") return body.detail;
    return `the API answered HTTP ${status}`;
  }

  async function api(method, path, key) {
    const apiKey = key || sessionStorage.getItem(KEY_SLOT);
    if (!apiKey) throw new ApiError(401, "sign in with an API key");
    let resp;
    try {
      resp = await fetch(path, {
        method,
        headers: { Authorization: `Bearer ${apiKey}`, Accept: "application/json" },
        cache: "no-store",
        credentials: "omit",
      });
    } catch (err) {
      throw new ApiError(0, `cannot reach the API (${err.message})`);
    }
    let body = null;
    try {
      body = await resp.json();
    } catch (_) {
      body = null;
    }
    if (!resp.ok) throw new ApiError(resp.status, messageOf(resp.status, body));
    return body;
  }

  // ------------------------------------------------------------------------------------ navigation

  function stopWork() {
    state.gen += 1;
    if (state.timer !== null) clearTimeout(state.timer);
    state.timer = null;
    state.artifactSig = null;
  }

  function clearViews() {
    for (const id of ["job-rows", "stages", "overall", "cost", "timing", "failure-rows", "shard-rows",
      "previews", "artifact-rows"]) {
      $(id).replaceChildren();
    }
    for (const id of ["list-error", "job-error", "job-body", "failures-card", "shards-card", "report-link",
      "job-retry",
      "job-cancel", "job-empty", "artifact-empty"]) {
      show($(id), false);
    }
    state.stageNodes = null;
    state.overall = null;
    setText($("job-title"), "Job");
    setText($("job-status"), "");
    setText($("list-updated"), "");
    $("report-link").removeAttribute("href");
  }

  function showOnly(viewId) {
    for (const id of ["login-view", "list-view", "job-view"]) show($(id), id === viewId);
    const key = sessionStorage.getItem(KEY_SLOT);
    show($("logout"), Boolean(key) && viewId !== "login-view");
    show($("who"), Boolean(key) && viewId !== "login-view");
    setText($("who"), key ? `key ${key.slice(0, 11)}…` : "");
  }

  function logout(message) {
    sessionStorage.removeItem(KEY_SLOT);
    stopWork();
    clearViews();
    showLogin(message);
    if (window.location.hash !== "#/login") history.replaceState(null, "", "#/login");
  }

  function showLogin(message) {
    showOnly("login-view");
    setText($("login-error"), message || "");
    show($("login-error"), Boolean(message));
    $("api-key").focus();
  }

  // Runs ``step`` now and again after the delay it returns (null stops), never two at once.
  function poll(step) {
    const gen = state.gen;
    const tick = async () => {
      if (gen !== state.gen) return;
      let delay = null;
      try {
        delay = await step(gen);
      } catch (err) {
        if (gen !== state.gen) return;
        if (err instanceof ApiError && err.status === 401) {
          logout(err.message);
          return;
        }
        throw err;
      }
      if (gen === state.gen && delay !== null) state.timer = setTimeout(tick, delay);
    };
    tick().catch((err) => console.error(err));
  }

  function route() {
    stopWork();
    clearViews();
    if (!sessionStorage.getItem(KEY_SLOT)) {
      showLogin("");
      return;
    }
    const m = /^#\/jobs\/([^/]+)$/.exec(window.location.hash);
    if (m) {
      showOnly("job-view");
      poll((gen) => refreshJob(gen, decodeURIComponent(m[1])));
    } else {
      if (window.location.hash !== "#/jobs") history.replaceState(null, "", "#/jobs");
      showOnly("list-view");
      poll(refreshList);
    }
  }

  // -------------------------------------------------------------------------------------- job list

  async function refreshList(gen) {
    let page;
    try {
      page = await api("GET", "/v1/jobs?limit=100");
    } catch (err) {
      if (gen !== state.gen || (err instanceof ApiError && err.status === 401)) throw err;
      setText($("list-error"), err.message);
      show($("list-error"), true);
      return LIST_POLL_MS;
    }
    if (gen !== state.gen) return null;
    show($("list-error"), false);
    const rows = (page.items || []).map((job) => {
      const pct = Math.round(100 * (Number(job.progress) || 0));
      const link = el("a", { href: `#/jobs/${encodeURIComponent(job.id)}`, className: "mono", text: job.id });
      return el(
        "tr",
        { "data-job": job.id },
        el("td", {}, link),
        el("td", { text: job.pipeline }),
        el("td", {}, badge(job.status)),
        el("td", {}, el("div", { className: "bar-row" }, bar(pct, 0, 100, "job progress"),
          el("span", { className: "bar-label", text: `${pct}%` }))),
        el("td", { className: "muted", text: fmtAge(job.created_at) }),
      );
    });
    $("job-rows").replaceChildren(...rows);
    show($("job-table"), rows.length > 0);
    show($("job-empty"), rows.length === 0);
    const more = page.next_cursor ? " · showing the newest 100" : "";
    setText($("list-updated"), `updated ${new Date().toLocaleTimeString()}${more}`);
    return LIST_POLL_MS;
  }

  // --------------------------------------------------------------------------------------- job page

  // Seconds left in a running stage from its own shard throughput: elapsed / done × remaining.
  function stageEta(st, now) {
    const started = parseTime(st.started_at);
    if (st.status !== "running" || started === null || !(st.shards_done > 0) || !(st.shards_total > 0)) {
      return null;
    }
    const remaining = Math.max(0, st.shards_total - st.shards_done - st.shards_failed);
    return (((now - started) / 1000) / st.shards_done) * remaining;
  }

  // Seconds of data generated so far: the API's roll-up of the render (else plan) shards' data_s.
  function dataSeconds(job) {
    const s = job.cost && job.cost.data_s;
    return typeof s === "number" && Number.isFinite(s) && s > 0 ? s : null;
  }

  function fact(dl, term, value, id) {
    dl.append(el("dt", { text: term }), el("dd", { text: value, id }));
  }

  function stageNodes(name) {
    const parts = {
      badge: el("span", { className: "badge" }),
      counts: el("span", { className: "muted small stage-counts" }),
      bar: bar(0, 0, 0, `${name} shards`),
      error: el("p", { className: "error small", hidden: "" }),
    };
    parts.node = el("div", { className: "stage", "data-stage": name },
      el("div", { className: "stage-head" }, el("span", { className: "stage-name", text: name }), parts.badge,
        parts.counts),
      parts.bar, parts.error);
    return parts;
  }

  function renderStages(job, now) {
    const stages = job.stages || [];
    const names = stages.map((st) => st.name);
    if (!state.stageNodes || state.stageNodes.names.join("\n") !== names.join("\n")) {
      const byName = new Map(names.map((n) => [n, stageNodes(n)]));
      state.stageNodes = { names, byName };
      $("stages").replaceChildren(...[...byName.values()].map((p) => p.node));
    }
    for (const st of stages) {
      const parts = state.stageNodes.byName.get(st.name);
      const total = st.shards_total || 0;
      const planless = st.status === "succeeded" && total === 0; // nothing to shard: full once done
      const counts = total > 0 ? `${st.shards_done}/${total} shards` : st.status === "pending" ? "not planned yet" : "";
      const failed = st.shards_failed > 0 ? ` · ${st.shards_failed} failed` : "";
      const eta = stageEta(st, now);
      setBadge(parts.badge, st.status);
      setText(parts.counts, `${counts}${failed}${eta === null ? "" : ` · ETA ${fmtDuration(eta)}`}`);
      updateBar(parts.bar, planless ? 1 : st.shards_done || 0, st.shards_failed || 0, planless ? 1 : total);
      setText(parts.error, st.error || "");
      show(parts.error, Boolean(st.error));
    }

    if (!state.overall) {
      state.overall = {
        bar: bar(0, 0, 100, "job progress"),
        label: el("span", { className: "bar-label" }),
        eta: el("p", { className: "muted small", id: "overall-eta" }),
      };
      $("overall").replaceChildren(el("div", { className: "bar-row" }, state.overall.bar, state.overall.label),
        state.overall.eta);
    }
    const pct = Math.round(100 * (Number(job.progress) || 0));
    const started = parseTime(job.started_at);
    let overallEta = null;
    if (!TERMINAL.has(job.status) && started !== null && job.progress > 0) {
      overallEta = (((now - started) / 1000) / job.progress) * (1 - job.progress);
    }
    updateBar(state.overall.bar, pct, 0, 100);
    setText(state.overall.label, `${pct}%`);
    setText(state.overall.eta, overallEta === null ? "" : `about ${fmtDuration(overallEta)} left overall`);
  }

  function renderFacts(job, now) {
    const cost = job.cost || {};
    const dataS = dataSeconds(job);
    const perData = (h) => (dataS === null || typeof h !== "number" ? "—" : fmtNumber(h / (dataS / 3600)));
    const dl = el("dl", { className: "facts", id: "cost" });
    fact(dl, "Core-hours", fmtNumber(cost.core_hours), "cost-core-hours");
    fact(dl, "GPU-hours", fmtNumber(cost.gpu_hours), "cost-gpu-hours");
    fact(dl, "Data generated", dataS === null ? "—" : fmtDuration(dataS), "cost-data");
    fact(dl, "Core-hours per data-hour", perData(cost.core_hours), "cost-core-per-data");
    fact(dl, "GPU-hours per data-hour", perData(cost.gpu_hours), "cost-gpu-per-data");
    $("cost").replaceWith(dl);

    const created = parseTime(job.created_at);
    const started = parseTime(job.started_at);
    const finished = parseTime(job.finished_at);
    const end = finished === null ? now : finished;
    const runningEtas = (job.stages || []).map((st) => stageEta(st, now)).filter((x) => x !== null);
    const timing = el("dl", { className: "facts", id: "timing" });
    fact(timing, "Created", created === null ? "—" : `${new Date(created).toLocaleString()} (${fmtAge(job.created_at)})`);
    fact(timing, "Running for", started === null ? "—" : fmtDuration((end - started) / 1000));
    fact(timing, "Stage ETA", runningEtas.length ? fmtDuration(Math.max(...runningEtas)) : "—", "eta-stage");
    fact(timing, "Pipeline", job.pipeline || "—");
    $("timing").replaceWith(timing);
  }

  function renderFailures(job) {
    const rows = [];
    if (job.error) {
      rows.push(el("tr", {}, el("td", { text: "job" }), el("td", { text: "—" }), el("td", { text: "—" }),
        el("td", { className: "error-text", text: job.error })));
    }
    for (const f of job.failures || []) {
      rows.push(el("tr", { className: "failure" }, el("td", { text: f.stage }), el("td", { text: f.shard }),
        el("td", { text: f.attempts }), el("td", { className: "error-text", text: f.error || "—" })));
    }
    $("failure-rows").replaceChildren(...rows);
    show($("failures-card"), rows.length > 0);
  }

  function renderButtons(job) {
    const running = job.status === "queued" || job.status === "running";
    // a job failed by a verdict over its output (every stage ran) would regenerate the same data
    show($("job-retry"), job.status === "failed" && job.retryable !== false);
    $("job-retry").disabled = false;
    const cancel = $("job-cancel");
    show(cancel, running && !job.cancel_requested);
    if (Date.now() > state.cancelArmedUntil) {
      setText(cancel, "Cancel job");
      cancel.classList.remove("armed");
    }
  }

  function isImage(a) {
    return /\.(png|jpe?g|webp|gif)$/i.test(a.name || "") || /^image\/(png|jpeg|webp|gif)$/.test(a.content_type || "");
  }

  function isVideo(a) {
    return /_preview\.(mp4|webm)$/i.test(a.name || "");
  }

  function renderArtifacts(items) {
    const rows = [];
    const images = [];
    const videos = [];
    let report = null;
    for (const a of items) {
      const url = safeUrl(a.url);
      const name = el("td", {});
      name.append(url ? el("a", { href: url, target: "_blank", rel: "noopener noreferrer", className: "artifact-link",
        "data-key": a.key, text: a.name }) : el("span", { text: a.name }));
      const shard = a.shard === null || a.shard === undefined ? "—" : a.shard;
      rows.push(el("tr", { "data-key": a.key }, name, el("td", { text: a.stage }), el("td", { className: "num", text: shard }),
        el("td", { className: "num", text: fmtBytes(a.size_bytes) }), el("td", { className: "muted", text: a.content_type })));
      if (!url) continue;
      if (baseName(a.name) === "report.html" && report === null) report = url;
      else if (isVideo(a)) videos.push([a, url]);
      else if (isImage(a)) images.push([a, url]);
    }
    $("artifact-rows").replaceChildren(...rows);
    show($("artifact-empty"), rows.length === 0);

    const link = $("report-link");
    if (report) link.href = report;
    else link.removeAttribute("href");
    show(link, report !== null);

    const figures = [];
    for (const [a, url] of videos.slice(0, MAX_VIDEO_PREVIEWS)) {
      const video = el("video", { src: url, controls: "", muted: "", loop: "", playsinline: "", preload: "metadata",
        className: "preview-media" });
      video.muted = true;
      figures.push(el("figure", { className: "preview" }, video, el("figcaption", { text: baseName(a.name) })));
    }
    for (const [a, url] of images.slice(0, MAX_IMAGE_PREVIEWS)) {
      const img = el("img", { src: url, alt: baseName(a.name), loading: "lazy", className: "preview-media" });
      figures.push(el("figure", { className: "preview" }, el("a", { href: url, target: "_blank", rel: "noopener noreferrer" }, img),
        el("figcaption", { text: baseName(a.name) })));
    }
    const hidden = Math.max(0, images.length - MAX_IMAGE_PREVIEWS) + Math.max(0, videos.length - MAX_VIDEO_PREVIEWS);
    if (hidden > 0) figures.push(el("p", { className: "muted small", text: `${hidden} more previews in the list below` }));
    $("previews").replaceChildren(...figures);
  }

  function renderShards(items) {
    // One row per shard; the history cell lists its executions "#token outcome (worker)", oldest first.
    const rows = items.map((sh) => {
      const history = (sh.history || []).map((e) => {
        const worker = e.worker ? ` (${e.worker})` : "";
        return `#${e.token} ${e.outcome || "running"}${worker}`;
      }).join(" → ");
      const cls = sh.executions > 1 ? "reexecuted" : "";
      return el("tr", { className: cls }, el("td", { text: sh.stage }), el("td", { text: sh.position }),
        el("td", {}, badge(sh.status)), el("td", { text: sh.executions }),
        el("td", { text: sh.worker || "—" }), el("td", { text: history || "—" }));
    });
    $("shard-rows").replaceChildren(...rows);
    show($("shards-card"), rows.length > 0);
  }

  async function refreshArtifacts(gen, jobId, job) {
    // Presigned URLs change on every call: refetch only when the job moved, and redraw only when the
    // set of artifacts changed (so a playing preview is not restarted every second).
    const progressSig = `${job.status}|${(job.stages || []).map((s) => `${s.shards_done}/${s.status}`).join(",")}`;
    if (state.artifactSig && state.artifactSig.progress === progressSig) return;
    const body = await api("GET", `/v1/jobs/${encodeURIComponent(jobId)}/artifacts`);
    if (gen !== state.gen) return;
    const shards = await api("GET", `/v1/jobs/${encodeURIComponent(jobId)}/shards?limit=500`);
    if (gen !== state.gen) return;
    renderShards(shards.items || []);
    const items = body.items || [];
    const setSig = items.map((a) => `${a.key}:${a.size_bytes}`).join("|");
    if (!state.artifactSig || state.artifactSig.set !== setSig) renderArtifacts(items);
    state.artifactSig = { progress: progressSig, set: setSig };
  }

  async function refreshJob(gen, jobId) {
    let job;
    try {
      job = await api("GET", `/v1/jobs/${encodeURIComponent(jobId)}`);
    } catch (err) {
      if (gen !== state.gen || (err instanceof ApiError && err.status === 401)) throw err;
      setText($("job-error"), err.message);
      show($("job-error"), true);
      if (err instanceof ApiError && err.status === 404) {
        show($("job-body"), false);
        show($("job-retry"), false);
        show($("job-cancel"), false);
        setText($("job-status"), "");
        return null;
      }
      return JOB_POLL_MS;
    }
    if (gen !== state.gen) return null;
    show($("job-error"), false);
    const now = Date.now();
    setText($("job-title"), `Job ${job.id}`);
    setBadge($("job-status"), job.status, job.cancel_requested && !TERMINAL.has(job.status) ? "cancelling" : "");
    renderStages(job, now);
    renderFacts(job, now);
    renderFailures(job);
    renderButtons(job);
    show($("job-body"), true);
    try {
      await refreshArtifacts(gen, jobId, job);
    } catch (err) {
      if (gen !== state.gen || (err instanceof ApiError && err.status === 401)) throw err;
      setText($("job-error"), `artifacts: ${err.message}`);
      show($("job-error"), true);
    }
    return TERMINAL.has(job.status) ? FINISHED_POLL_MS : JOB_POLL_MS;
  }

  async function jobAction(action) {
    const m = /^#\/jobs\/([^/]+)$/.exec(window.location.hash);
    if (!m) return;
    const jobId = decodeURIComponent(m[1]);
    const gen = state.gen;
    try {
      await api("POST", `/v1/jobs/${encodeURIComponent(jobId)}/${action}`);
    } catch (err) {
      if (gen !== state.gen) return;
      if (err instanceof ApiError && err.status === 401) {
        logout(err.message);
        return;
      }
      setText($("job-error"), `${action}: ${err.message}`);
      show($("job-error"), true);
      return;
    }
    if (gen === state.gen) route(); // restart polling at once, at the running pace
  }

  // ------------------------------------------------------------------------------------------- wiring

  function init() {
    $("login-form").addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const key = $("api-key").value.trim();
      if (!key) return;
      const button = $("login-submit");
      button.disabled = true;
      try {
        await api("GET", "/v1/jobs?limit=1", key); // a wrong key gets the API's 401 message here
        stopWork();
        clearViews();
        sessionStorage.setItem(KEY_SLOT, key);
        $("api-key").value = "";
        if (window.location.hash.startsWith("#/jobs")) route();
        else window.location.hash = "#/jobs";
      } catch (err) {
        setText($("login-error"), err.message);
        show($("login-error"), true);
      } finally {
        button.disabled = false;
      }
    });
    $("logout").addEventListener("click", () => logout(""));
    $("job-retry").addEventListener("click", () => {
      $("job-retry").disabled = true;
      jobAction("retry");
    });
    $("job-cancel").addEventListener("click", () => {
      const cancel = $("job-cancel");
      if (Date.now() > state.cancelArmedUntil) { // first click arms, the second (within 4 s) cancels
        state.cancelArmedUntil = Date.now() + 4000;
        setText(cancel, "Click again to cancel");
        cancel.classList.add("armed");
        return;
      }
      state.cancelArmedUntil = 0;
      cancel.disabled = true;
      jobAction("cancel").finally(() => {
        cancel.disabled = false;
      });
    });
    window.addEventListener("hashchange", route);
    route();
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
