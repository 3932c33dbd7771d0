// The page's logic: compose a goal, show /decompose's plan, run /episode and /episode/video,
// list /models. Plain browser JavaScript, no build step and nothing fetched from elsewhere.
// Every number it shows comes from the service; every error is the service's own
// {"error": {"code", "message", "field"}}, shown as sent, with the named field marked.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const KEY_STORE = "davenport.apiKey";
  // The page lives at <base>/ui/ and the API at <base>/, so relative URLs work behind a prefix.
  const API = "../";
  const PLAN_SEQUENCES = ["zxz", "zyz", "xyx", "xzx", "yxy", "yzy",
    "xyz", "xzy", "yxz", "yzx", "zxy", "zyx"];
  const EULER_SEQUENCES = [...PLAN_SEQUENCES, ...PLAN_SEQUENCES.map((s) => s.toUpperCase())];
  const DEG = 180 / Math.PI;

  class ApiFailure extends Error {
    constructor(status, code, message, field) {
      super(message);
      this.status = status; this.code = code; this.field = field;
    }
  }

  // ------------------------------------------------------------------ HTTP
  function requestHeaders(json) {
    const h = {};
    if (json) h["Content-Type"] = "application/json";
    const key = sessionStorage.getItem(KEY_STORE);
    if (key) h.Authorization = `Bearer ${key}`;
    return h;
  }

  async function call(path, { body, query, blob = false } = {}) {
    let url = API + path;
    if (query) url += `?${new URLSearchParams(query)}`;
    const post = body !== undefined;
    let response;
    try {
      response = await fetch(url, {
        method: post ? "POST" : "GET", headers: requestHeaders(post),
        body: post ? JSON.stringify(body) : undefined, cache: "no-store",
      });
    } catch (exc) {
      throw new ApiFailure(0, "unreachable", `could not reach the service (${exc.message})`, null);
    }
    if (!response.ok) {
      let detail = null;
      try { detail = (await response.json()).error; } catch (_) { /* not our error body */ }
      if (detail && detail.message) {
        throw new ApiFailure(response.status, detail.code, detail.message, detail.field || null);
      }
      throw new ApiFailure(response.status, "http_error",
        `${response.status} ${response.statusText || "error"}`, null);
    }
    return blob ? { blob: await response.blob(), headers: response.headers } : response.json();
  }

  // ------------------------------------------------------------------ errors
  function clearErrors() {
    const box = $("error");
    box.hidden = true; box.replaceChildren();
    document.querySelectorAll("[aria-invalid]").forEach((el) => el.removeAttribute("aria-invalid"));
    document.querySelectorAll(".field-error").forEach((el) => el.remove());
  }

  // The page element for a field the service names: 'rotation.euler.angles[1]' (or 'target...')
  // is the second angle input; a name without its own input falls back to its parent's.
  function fieldElement(field) {
    let name = field.replace(/^(rotation|target)(?=$|[.[])/, "goal");
    for (;;) {
      const el = document.querySelector(`[data-field="${CSS.escape(name)}"]`);
      if (el && !el.closest("[hidden]")) return el;
      const parent = name.replace(/(\[\d+\]|\.[^.[]*)$/, "");
      if (parent === name || !parent) return null;
      name = parent;
    }
  }

  function showError(err, during) {
    if (!(err instanceof ApiFailure)) err = new ApiFailure(0, "page_error", String(err), null);
    const box = $("error");
    const head = document.createElement("strong");
    head.textContent = `${during} failed: ${err.status ? `${err.status} ` : ""}${err.code}`;
    box.replaceChildren(head);
    if (err.field) {
      const f = document.createElement("code");
      f.className = "field-name";
      f.textContent = err.field;
      box.append(" · field ", f);
    }
    const msg = document.createElement("div");
    msg.className = "message";
    msg.textContent = err.message;
    box.append(msg);
    if (err.status === 401) {
      const hint = document.createElement("div");
      hint.textContent = "Enter the service's API key above and press \u201cUse key\u201d.";
      box.append(hint);
      $("api-key").setAttribute("aria-invalid", "true");
    }
    box.hidden = false;
    const el = err.field && fieldElement(err.field);
    if (el) {
      el.setAttribute("aria-invalid", "true");
      const note = document.createElement("span");
      note.className = "field-error";
      // The banner has the whole message; beside the field, its gist (no repeated field name).
      const gist = err.message.startsWith(`${err.field}: `)
        ? err.message.slice(err.field.length + 2) : err.message;
      note.textContent = gist.length > 70 ? `${gist.slice(0, 69)}…` : gist;
      note.title = err.message;
      el.insertAdjacentElement("afterend", note);
    }
  }

  // ------------------------------------------------------------------ progress
  let timer = null;
  function phase(step, label) {
    const t0 = performance.now();
    $("progress-box").hidden = false;
    $("progress").value = step - 0.5;
    clearInterval(timer);
    const tick = () => {
      $("progress-text").textContent =
        `step ${step} of 3: ${label} ${((performance.now() - t0) / 1000).toFixed(1)} s`;
    };
    tick();
    timer = setInterval(tick, 100);
  }
  function phaseDone() {
    clearInterval(timer); timer = null;
    $("progress-box").hidden = true;
  }

  // ------------------------------------------------------------------ request bodies
  // Numbers as typed; anything else goes as the raw text, so the service names the field.
  function numberOrRaw(el) {
    const raw = el.value.trim();
    const n = Number(raw);
    return raw !== "" && Number.isFinite(n) ? n : raw;
  }

  function goalRotation() {
    if ($("goal-kind").value === "quaternion") {
      return { quaternion: [0, 1, 2, 3].map((i) => numberOrRaw($(`quat-${i}`))) };
    }
    return { euler: { sequence: $("euler-seq").value.trim(),
      angles: [0, 1, 2].map((i) => numberOrRaw($(`angle-${i}`))), degrees: true } };
  }

  const decomposeBody = () => ({ target: goalRotation(), sequence: $("sequence").value,
    split_large: $("split-large").checked });

  function episodeBody(record) {
    return { [$("goal-role").value]: goalRotation(), sequence: $("sequence").value,
      mode: $("mode").value, split_large: $("split-large").checked,
      seed: numberOrRaw($("seed")), steps_per_stage: numberOrRaw($("steps")), record };
  }

  // ------------------------------------------------------------------ rendering
  const fmt = (x, d = 3) => (typeof x === "number" ? x.toFixed(d) : String(x));
  const quatText = (q) => `[${q.map((x) => fmt(x)).join(", ")}]`;
  const axisText = (axis) => (Array.isArray(axis) ? `[${axis.map((x) => fmt(x, 2)).join(", ")}]`
    : axis ?? "end-to-end");
  const axisClass = (axis) => (typeof axis === "string" ? `axis axis-${axis}` : "axis");
  const angleText = (rad) => `${fmt(rad * DEG, 1)}° (${fmt(rad, 3)} rad)`;

  function cell(row, content, cls) {
    const td = document.createElement("td");
    if (content instanceof Node) td.append(content); else td.textContent = content;
    if (cls) td.className = cls;
    row.append(td);
    return td;
  }

  function emptyRow(tbody, cols, text) {
    const tr = document.createElement("tr");
    const td = cell(tr, text, "muted");
    td.colSpan = cols;
    tbody.replaceChildren(tr);
  }

  // The angle between two orientations, sign-invariant (as the service measures success).
  function angleBetween(a, b) {
    const qa = Cube.normQuat(a), qb = Cube.normQuat(b);
    const d = Math.abs(qa[0] * qb[0] + qa[1] * qb[1] + qa[2] * qb[2] + qa[3] * qb[3]);
    return 2 * Math.acos(Math.min(1, d));
  }

  const view = { goal: null, trajectory: null };
  function drawView(t) {
    const canvas = $("view3d");
    const traj = view.trajectory;
    if (traj && traj.length) {
      const q = traj[t];
      Cube.draw(canvas, { q, goal: view.goal });
      $("scrub-text").textContent = `step ${t} of ${traj.length - 1}` +
        (view.goal ? ` · ${fmt(angleBetween(q, view.goal) * DEG, 1)}° from the goal` : "");
    } else {
      Cube.draw(canvas, { q: [1, 0, 0, 0], goal: view.goal });
      $("scrub-text").textContent = "solid: the start (identity) · wireframe: the goal";
    }
  }

  function renderPlan(dec) {
    const tbody = $("plan-table").tBodies[0];
    tbody.replaceChildren();
    dec.stages.forEach((stage, i) => {
      const tr = document.createElement("tr");
      cell(tr, String(i + 1));
      cell(tr, axisText(stage.axis), axisClass(stage.axis));
      cell(tr, angleText(stage.angle));
      const sketch = document.createElement("canvas");
      sketch.width = 64; sketch.height = 64; sketch.className = "sketch";
      sketch.setAttribute("aria-label", `cube after stage ${i + 1}`);
      Cube.draw(sketch, { q: stage.goal, axis: stage.axis_vector, axisName: stage.axis,
        worldAxes: false });
      cell(tr, sketch);
      cell(tr, quatText(stage.goal), "mono");
      tbody.append(tr);
    });
    if (!dec.stages.length) emptyRow(tbody, 5, "no stage: the goal is the start orientation");
    const absolute = $("goal-role").value === "target";
    $("plan-caption").textContent = `(/decompose: ${dec.sequence}, ${dec.n_rotations} ` +
      `rotation${dec.n_rotations === 1 ? "" : "s"}, recomposition error ` +
      `${dec.recomposition_error.toExponential(1)} rad; from the identity` +
      (absolute ? ", while the episode starts from the settled cube, so its stages may differ)"
        : ", as the episode applies it to the settled cube)");
    if (!view.trajectory) { view.goal = dec.target; drawView(0); }
  }

  function planFailed() {  // never leave an old plan beside an error about the new input
    emptyRow($("plan-table").tBodies[0], 5, "no plan: see the error above");
    $("plan-caption").textContent = "(/decompose)";
  }

  // How a stage's planned turn ran, beside its round: the two halves of one turn share
  // a round and an angle, and this says which is which.
  const MOVE_PARTS = {
    halves: ["half 1 of 2", "half 2 of 2"],
    other_way: ["the other way, 1 of 2", "the other way, 2 of 2"],
    out_and_back: ["out past the goal", "back to it"],
    hold: ["holding the target"],
  };
  function moveText(stage) {
    const parts = MOVE_PARTS[stage.move];
    return parts ? ` · ${parts[stage.part] || stage.move}` : "";
  }

  function renderEpisode(ep) {
    const tbody = $("episode-table").tBodies[0];
    tbody.replaceChildren();
    ep.stages.forEach((stage, i) => {
      const tr = document.createElement("tr");
      cell(tr, String(i + 1));
      cell(tr, axisText(stage.axis), axisClass(stage.axis));
      cell(tr, angleText(stage.angle));
      cell(tr, stage.model, "mono");
      cell(tr, String(stage.steps));
      cell(tr, stage.success ? "✓ yes" : "✗ no", stage.success ? "ok success" : "bad success");
      cell(tr, angleText(stage.angle_error), "angle-error");
      cell(tr, String(stage.attempt) + moveText(stage));
      tbody.append(tr);
    });
    if (!ep.stages.length) emptyRow(tbody, 8, "no stage was needed");
    const summary = $("episode-summary");
    summary.className = ep.success ? "ok" : "bad";
    summary.textContent = `${ep.success ? "success" : "failure"}: final angle error ` +
      `${angleText(ep.angle_error)}, ${ep.steps} steps${ep.dropped ? ", cube dropped" : ""}, ` +
      `sequence ${ep.sequence}, seed ${ep.seed}, ${fmt(ep.elapsed_s, 2)} s on the service`;
    view.goal = ep.target;
    view.trajectory = ep.trajectory ? ep.trajectory.quaternion : null;
    const scrub = $("scrub");
    if (view.trajectory) {
      scrub.max = String(view.trajectory.length - 1);
      scrub.disabled = false;
      play();
    } else {
      scrub.disabled = true; drawView(0);
    }
  }

  let playing = 0;
  function play() {  // once through the trajectory in about two seconds, then stay at the end
    const id = ++playing, n = view.trajectory.length, t0 = performance.now();
    const frame = (now) => {
      if (id !== playing || !view.trajectory) return;
      // a frame's timestamp may precede t0 (it is the frame's start): clamp at step 0
      const t = Math.max(0, Math.min(n - 1, Math.floor(((now - t0) / 2000) * n)));
      $("scrub").value = String(t); drawView(t);
      if (t < n - 1) requestAnimationFrame(frame);
    };
    requestAnimationFrame(frame);
  }

  let videoUrl = null;
  function showVideo(result) {
    if (videoUrl) URL.revokeObjectURL(videoUrl);
    videoUrl = URL.createObjectURL(result.blob);
    const img = $("video");
    img.src = videoUrl;
    img.hidden = false;
    const ok = result.headers.get("X-Episode-Success");
    $("video-caption").textContent = `/episode/video: ${(result.blob.size / 1024).toFixed(0)} KiB GIF` +
      (ok ? `, success ${ok}, ${result.headers.get("X-Episode-Steps")} steps` : "");
  }

  function resetEpisode() {
    playing++;
    view.trajectory = null;
    $("scrub").disabled = true;
    emptyRow($("episode-table").tBodies[0], 8, "running…");
    $("episode-summary").className = "muted";
    $("episode-summary").textContent = "running…";
    $("video").hidden = true;
    $("video").removeAttribute("src");
    $("video-caption").textContent = "the GIF appears here after the episode";
  }

  // ------------------------------------------------------------------ actions
  let busy = false, planSeq = 0;
  function setBusy(on) {
    busy = on;
    $("run").disabled = on; $("plan").disabled = on;
    $("episode-box").setAttribute("aria-busy", String(on));
  }

  async function plan() {
    const id = ++planSeq;
    try {
      const dec = await call("decompose", { body: decomposeBody() });
      if (id === planSeq) { clearErrors(); renderPlan(dec); }
    } catch (err) {
      if (id === planSeq) { clearErrors(); showError(err, "Plan"); planFailed(); }
    }
  }

  let planTimer = null, planPending = false;
  function schedulePlan() {  // errors for bad input show while typing, as the service sends them
    clearTimeout(planTimer);
    planTimer = setTimeout(() => { if (busy) planPending = true; else plan(); }, 350);
  }

  async function run(ev) {
    if (ev) ev.preventDefault();
    if (busy) return;
    setBusy(true); clearErrors(); clearTimeout(planTimer); planSeq++; planPending = false;
    let during = "Plan";
    try {
      phase(1, "planning (/decompose)…");
      resetEpisode();
      renderPlan(await call("decompose", { body: decomposeBody() }));
      during = "Episode";
      phase(2, "running the episode (/episode)…");
      renderEpisode(await call("episode", { body: episodeBody("trajectory") }));
      during = "Video";
      phase(3, "rendering the GIF (/episode/video)…");
      showVideo(await call("episode/video", { body: episodeBody("summary"),
        query: { size: $("video-size").value }, blob: true }));
    } catch (err) {
      showError(err, during);
      if (during === "Plan") planFailed();
      if (during !== "Video") {
        $("episode-summary").textContent = "not run";
        emptyRow($("episode-table").tBodies[0], 8, "not run");
      } else {
        $("video-caption").textContent = "no GIF: see the error above";
      }
    } finally {
      phaseDone(); setBusy(false);
      if (planPending) { planPending = false; schedulePlan(); }  // edits made while it ran
    }
  }

  // True when the models are listed (the key, if one is needed, is right).
  async function loadModels() {
    const tbody = $("models-table").tBodies[0];
    try {
      const { models } = await call("models");
      tbody.replaceChildren();
      for (const m of models) {
        const tr = document.createElement("tr");
        cell(tr, m.name, "mono");
        cell(tr, m.task);
        cell(tr, m.axis ?? "end-to-end");
        // a fine-tuned model's own steps, and what its lineage trained when that is more
        const own = m.env_steps == null ? "—" : m.env_steps.toLocaleString("en-US");
        const budget = m.budget_env_steps;
        cell(tr, budget != null && budget !== m.env_steps
          ? `${own} (${budget.toLocaleString("en-US")} with its parent's)` : own);
        const measured = m.success == null ? "not measured"
          : `${(100 * m.success).toFixed(1)}% of ${m.evaluated_episodes} episodes`;
        cell(tr, measured + (m.untrained ? " (untrained)" : ""), "success-rate");
        cell(tr, `${m.sha256.slice(0, 12)}…`, "mono");
        tbody.append(tr);
      }
      if (!models.length) emptyRow(tbody, 6, "no model loaded");
      const axes = new Set(models.map((m) => m.axis).filter(Boolean));
      const missing = ["x", "y", "z"].filter((a) => !axes.has(a));
      $("models-note").textContent = missing.length
        ? `primitives loaded: ${[...axes].sort().join(", ") || "none"}; a goal whose plan needs a ` +
          `stage about ${missing.join(" or ")} is refused (422) until that primitive ships`
        : "primitives loaded: x, y, z: any goal can be chained";
      return true;
    } catch (err) {
      emptyRow(tbody, 6, `not loaded: ${err.message}`);
      showError(err, "Models");
      return false;
    }
  }

  async function loadReady() {
    const pill = $("ready");
    try {
      const r = await call("readyz");
      pill.textContent = `ready · ${r.models} model${r.models === 1 ? "" : "s"} · ` +
        `${r.pool_threads} pool thread${r.pool_threads === 1 ? "" : "s"}`;
      pill.className = "pill ok";
    } catch (err) {
      pill.textContent = `not ready: ${err.message}`;
      pill.className = "pill bad";
    }
  }

  function keyState() {
    $("key-state").textContent = sessionStorage.getItem(KEY_STORE)
      ? "a key is set for this tab (session storage), sent as Authorization: Bearer"
      : "no key set";
  }

  function useKey() {
    const key = $("api-key").value.trim();
    if (key) sessionStorage.setItem(KEY_STORE, key); else sessionStorage.removeItem(KEY_STORE);
    keyState(); clearErrors();
    loadModels().then((ok) => { if (ok) plan(); });
  }

  function init() {
    const seqSelect = $("sequence");
    // z-y-z first and selected: /episode's default, the best measured chain (#12)
    const label = (s) => s.split("").join("-") + (s === "zyz" ? " (best measured)" : "");
    const order = ["zyz", "auto", ...PLAN_SEQUENCES.filter((s) => s !== "zyz")];
    seqSelect.append(...order.map((s) => new Option(
      s === "auto" ? "auto (fewest stages)" : label(s), s, s === "zyz", s === "zyz")));
    $("euler-seqs").append(...EULER_SEQUENCES.map((s) => new Option(s, s)));
    $("api-key").value = sessionStorage.getItem(KEY_STORE) || "";
    keyState();

    $("key-save").addEventListener("click", useKey);
    $("api-key").addEventListener("keydown", (e) => { if (e.key === "Enter") useKey(); });
    $("key-forget").addEventListener("click", () => {
      sessionStorage.removeItem(KEY_STORE); $("api-key").value = ""; keyState();
    });
    $("goal-kind").addEventListener("change", () => {
      const quat = $("goal-kind").value === "quaternion";
      $("quat-fields").hidden = !quat; $("euler-fields").hidden = quat;
    });
    $("goal-form").addEventListener("submit", run);
    $("goal-form").addEventListener("input", schedulePlan);
    $("goal-form").addEventListener("change", schedulePlan);
    $("plan").addEventListener("click", () => { clearTimeout(planTimer); plan(); });
    $("scrub").addEventListener("input", () => { playing++; drawView(Number($("scrub").value)); });

    drawView(0);
    loadReady();
    loadModels().then((ok) => { if (ok) plan(); });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", init);
  else init();
})();
