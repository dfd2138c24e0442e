// dyntex preview: plays the loop the server renders, draws the rig over it, edits the scene through
// the JSON API (PATCH /api/scene) and saves it (POST /api/save). No library, nothing fetched from
// elsewhere. Frames come as JPEGs of one revision of the edited scene; only frames of the newest
// revision are shown, so what plays is always the scene as edited.
"use strict";
(() => {
  const params = new URLSearchParams(location.search);
  const token = params.get("token") || "";
  const $ = (id) => document.getElementById(id);
  const AHEAD = 40, MAX_INFLIGHT = 4, KEEP_DECODED = 48;
  const P = window.preview = {
    state: null, rev: -1, shownRev: -1, frame: 0, playing: true, overlay: true, selected: null,
    shownTimes: [], scale: 1, entries: new Map(), pose: null, poseFrame: -1,
  };
  let inflight = 0, nextDue = 0, drawing = null, drag = null, poseBusy = false, patching = 0, motionDue = false;
  let listed = "";

  async function api(path, method = "GET", body) {
    const opts = { method, headers: { "X-Dyntex-Token": token } };
    if (body !== undefined) { opts.body = JSON.stringify(body); opts.headers["Content-Type"] = "application/json"; }
    const r = await fetch(path, opts);
    const data = await r.json().catch(() => ({ error: `HTTP ${r.status}` }));
    return { ok: r.ok, status: r.status, data };
  }
  function message(text, bad) { const m = $("message"); m.textContent = text; m.className = bad ? "bad" : ""; }

  // ------------------------------------------------------------------ state
  function skeletons() { return P.state.layers.flatMap((l, li) => l.skeletons.map((s) => ({ ...s, layer: li }))); }
  function setState(st) {
    const first = !P.state;
    if (!first && st.revision < P.rev) return;          // an answer overtaken by a newer one
    P.state = st; P.rev = st.revision;
    P.skel = skeletons();
    P.offsets = [0]; for (const s of P.skel) P.offsets.push(P.offsets[P.offsets.length - 1] + s.points.length);
    if (first) setupView();
    $("scrub").max = String(st.frames - 1);
    $("rev").textContent = `revision ${st.revision}${st.dirty ? " (unsaved)" : ""}`;
    $("path").textContent = st.path + (st.read_only ? " (built-in demo, read-only)" : "");
    if (P.frame >= st.frames) P.frame = 0;
    const list = $("skeletons"), keep = P.selected;
    const names = P.skel.map((s) => `${s.name} (${st.layers[s.layer].name})`);
    if (names.join("\n") !== listed) {          // rebuilt only when skeletons come or go
      listed = names.join("\n");
      list.replaceChildren(new Option("(select a skeleton)", ""), ...P.skel.map((s, i) => new Option(names[i], s.name)));
    }
    if (!P.skel.some((s) => s.name === keep)) P.selected = null;
    list.value = P.selected || "";
    const dl = $("draw-layer");
    if (!dl.options.length) dl.replaceChildren(...st.layers.map((l, i) => new Option(l.name, String(i))));
    fillFields();
    motionDue = true;               // the plots once the new motion plays: its first frames come first
  }
  async function refresh() { const r = await api("/api/scene"); if (r.ok) setState(r.data); }
  function firstWanted() { return P.playing ? (P.frame + 1) % P.state.frames : P.frame; }
  async function patch(body) {
    patching++;
    let r;
    // the page holds its frame while the edit is made (tick): the new motion starts right after it
    try { r = await api(`/api/scene?next=${firstWanted()}`, "PATCH", body); }
    finally { patching--; }
    if (r.ok) { clearErrors(); setState(r.data); message(`revision ${r.data.revision}: ${r.data.rebuilt || ""}`); }
    else { message(r.data.error || `HTTP ${r.status}`, true); }
    return r;
  }
  P.patch = patch;

  // ------------------------------------------------------------------ fields
  const SKEL = [["frequency", 0.05, 10, 0.01], ["amplitude", 0, 100, 0.1], ["damping_time", 0.05, 10, 0.01],
    ["lean", -100, 100, 0.1], ["modes", 1, 4, 1], ["base_excitation", 0, 5, 0.01]];
  const WIND = [["speed", 1, 3000, 1], ["direction", -180, 180, 1], ["turbulence", 0, 2, 0.01],
    ["gust_size", 1, 3000, 1], ["strength", 0, 5, 0.01]];
  const SCENE = [["fps", 1, 120, 1], ["period", 0.5, 60, 0.1], ["seed", 0, 100000, 1]];
  const INTEGER = new Set(["modes", "seed"]);
  function buildFields(box, group, spec) {
    for (const [key, lo, hi, step] of spec) {
      const row = document.createElement("div"); row.className = "row";
      row.innerHTML = `<label for="${group}-${key}">${key}</label><input type="range" id="${group}-${key}-slider" min="${lo}" max="${hi}" step="${step}">` +
        `<input type="number" id="${group}-${key}" step="${step}"><span class="error" id="err-${group}-${key}"></span>`;
      box.appendChild(row);
      const num = row.querySelector("input[type=number]"), slider = row.querySelector("input[type=range]");
      slider.addEventListener("input", () => { num.value = slider.value; });
      slider.addEventListener("change", () => send(group, key, slider.value));
      num.addEventListener("change", () => send(group, key, num.value));
    }
  }
  async function send(group, key, text) {
    const v = INTEGER.has(key) ? parseInt(text, 10) : parseFloat(text);
    const value = Number.isFinite(v) ? v : text;
    let body;
    if (group === "skeleton") { if (!P.selected) return; body = { skeletons: { [P.selected]: { [key]: value } } }; }
    else body = { [group]: { [key]: value } };
    const r = await patch(body);
    if (!r.ok) {
      $(`err-${group}-${key}`).textContent = r.data.error || "";
      $(`${group}-${key}`).classList.add("refused");
    }
  }
  function clearErrors() {
    document.querySelectorAll(".error").forEach((e) => { e.textContent = ""; });
    document.querySelectorAll(".refused").forEach((e) => e.classList.remove("refused"));
  }
  function put(group, key, v) {
    const num = $(`${group}-${key}`), sl = $(`${group}-${key}-slider`);
    if (!num) return;
    num.value = v === undefined || v === null || v === "" ? "" : String(+(+v).toPrecision(6));
    if (num.value !== "") sl.value = num.value;
  }
  function fillFields() {
    const st = P.state, s = selectedSkeleton();
    for (const [k] of WIND) put("wind", k, st.wind[k]);
    for (const [k] of SCENE) put("scene", k, st.scene[k]);
    // no skeleton selected: the fields empty and disabled (no value is shown that no skeleton has), and a hint
    for (const [k] of SKEL) { put("skeleton", k, s ? s[k] : ""); $(`skeleton-${k}`).disabled = !s; $(`skeleton-${k}-slider`).disabled = !s; }
    $("skeleton-fields").classList.toggle("none", !s);
    $("skeleton-hint").textContent = s ? "" : "No skeleton selected: click one on the picture or pick it from the list to edit it.";
    $("delete").disabled = !s;
  }
  function selectedSkeleton() { return P.skel ? P.skel.find((s) => s.name === P.selected) : null; }
  function select(name) { P.selected = name || null; $("skeletons").value = P.selected || ""; clearErrors(); fillFields(); loadMotion(); drawOverlay(); }

  // ------------------------------------------------------------------ frames
  function setupView() {
    const st = P.state, w = st.scene.width, h = st.scene.height;
    P.scale = Math.min(1, Math.max(0.05, parseFloat(params.get("scale")) || Math.min(1, 960 / w)));
    P.scale = Math.round(P.scale * 1e4) / 1e4;
    const fc = $("frame"), oc = $("overlay");
    fc.width = Math.max(1, Math.round(w * P.scale)); fc.height = Math.max(1, Math.round(h * P.scale));
    oc.width = fc.width; oc.height = fc.height;
  }
  function want(n) {
    const e = P.entries.get(n);
    if (e && e.rev === P.rev) {
      if (!e.bmp && !e.decoding) {
        e.decoding = true;
        createImageBitmap(e.blob).then((b) => { e.bmp = b; e.decoding = false; }, () => { e.decoding = false; });
      }
      return;
    }
    // while an edit is made, frames asked for would be of the revision it replaces
    if ((e && e.loading) || inflight >= MAX_INFLIGHT || patching) return;
    const entry = e || { rev: -1 }; entry.loading = true; P.entries.set(n, entry);
    inflight++;
    fetch(`/api/frame/${n}.jpg?scale=${P.scale}&rev=${P.rev}&next=${firstWanted()}&token=${encodeURIComponent(token)}`)
      .then(async (r) => {
        if (!r.ok) throw new Error(String(r.status));
        const rev = parseInt(r.headers.get("X-Dyntex-Revision") || "-1", 10);
        const blob = await r.blob();
        if (rev >= entry.rev) {
          if (entry.bmp) entry.bmp.close();
          Object.assign(entry, { rev, blob, bmp: null, decoding: false });
          if (rev > P.rev) refresh();
        }
      }).catch(() => {}).finally(() => { entry.loading = false; inflight--; });
  }
  function schedule() {
    const F = P.state.frames;
    const first = P.playing ? 1 : 0;     // playing, the next frame is shown, never the one shown again
    for (let k = first; k < Math.min(AHEAD + first, F); k++) want((P.frame + k) % F);
    for (const [n, e] of P.entries) {
      const d = (n - P.frame + F) % F;
      if (e.bmp && d > KEEP_DECODED) { e.bmp.close(); e.bmp = null; }
    }
  }
  function ready(n) { const e = P.entries.get(n); return e && e.rev === P.rev && e.bmp ? e : null; }
  function show(n, e, ts) {
    $("frame").getContext("2d").drawImage(e.bmp, 0, 0, $("frame").width, $("frame").height);
    P.frame = n; P.shownRev = e.rev;
    P.shownTimes.push(ts);
    $("scrub").value = String(n); $("frameno").textContent = String(n);
    document.body.dataset.shownRevision = String(e.rev);
    if (P.overlay) loadPose(n); else clearOverlay();
    if (motionDue && e.rev === P.rev) { motionDue = false; loadMotion(); }
  }
  function tick(ts) {
    requestAnimationFrame(tick);
    if (!P.state) return;
    const F = P.state.frames, period = 1000 / P.state.scene.fps;
    schedule();
    if (P.playing && patching) {
      // while an edit is made the old motion holds still: the CPU is the edit's (the page and the
      // renderer share it), and the new motion replaces the old a moment later anyway
    } else if (P.playing) {
      const next = (P.frame + 1) % F, e = ready(next);
      if (e && ts >= nextDue - 4) { show(next, e, ts); nextDue = Math.max(nextDue + period, ts - period); }
    } else {
      const e = ready(P.frame);
      if (e && P.shownRev !== e.rev) show(P.frame, e, ts);
    }
    while (P.shownTimes.length && P.shownTimes[0] < ts - 1000) P.shownTimes.shift();
  }
  setInterval(() => { $("fps").textContent = `${P.shownTimes.length} fps`; }, 250);
  setInterval(async () => {
    if (!P.state || patching) return;
    const r = await api("/api/stats");
    if (r.ok && r.data.revision !== P.rev && !patching) refresh();
  }, 300);

  // ------------------------------------------------------------------ overlay
  async function loadPose(n) {
    if (poseBusy) return;
    poseBusy = true;
    try {
      const r = await fetch(`/api/pose/${n}.bin?token=${encodeURIComponent(token)}`);
      if (r.ok && parseInt(r.headers.get("X-Dyntex-Revision"), 10) === P.rev) {
        P.pose = new Float32Array(await r.arrayBuffer()); P.poseFrame = n; drawOverlay();
      }
    } catch (e) { /* the next frame asks again */ }
    poseBusy = false;
  }
  function clearOverlay() { const c = $("overlay"); c.getContext("2d").clearRect(0, 0, c.width, c.height); }
  function restPoints(s) { const o = P.state.layers[s.layer].offset; return s.points.map((p) => [p[0] + o[0], p[1] + o[1]]); }
  function drawOverlay() {
    const c = $("overlay"), g = c.getContext("2d"), k = P.scale;
    g.clearRect(0, 0, c.width, c.height);
    if (!P.state) return;
    const pose = P.pose && P.pose.length === 2 * P.offsets[P.offsets.length - 1] ? P.pose : null;
    // every line is drawn twice, a dark one under a bright one: it shows on any colour of the painting
    const twoTone = (width, colour) => {
      g.lineJoin = "round"; g.lineCap = "round";
      g.lineWidth = width + 1.75; g.strokeStyle = "rgba(0, 0, 0, 0.6)"; g.stroke();
      g.lineWidth = width; g.strokeStyle = colour; g.stroke();
    };
    if (P.overlay && pose) {
      g.beginPath();
      for (let i = 0; i < P.skel.length; i++) {
        for (let j = P.offsets[i]; j < P.offsets[i + 1]; j++) {
          const x = pose[2 * j] * k, y = pose[2 * j + 1] * k;
          if (j === P.offsets[i]) g.moveTo(x, y); else g.lineTo(x, y);
        }
      }
      twoTone(1.25, "#ffeb3b");
    }
    const s = selectedSkeleton();
    if (s) {
      const i = P.skel.indexOf(s);
      if (pose) {
        g.beginPath();
        for (let j = P.offsets[i]; j < P.offsets[i + 1]; j++) g.lineTo(pose[2 * j] * k, pose[2 * j + 1] * k);
        twoTone(3, "#ff4081");
      }
      const rest = drag && drag.name === s.name ? drag.points : restPoints(s);
      g.beginPath(); rest.forEach(([x, y]) => g.lineTo(x * k, y * k));
      g.lineWidth = 3; g.strokeStyle = "rgba(0, 0, 0, 0.8)"; g.stroke();
      g.lineWidth = 1.5; g.strokeStyle = "#00e5ff"; g.setLineDash([4, 3]); g.stroke(); g.setLineDash([]);
      rest.forEach(([x, y], j) => {
        g.beginPath(); g.arc(x * k, y * k, j === 0 ? 5 : 4, 0, 7);
        g.fillStyle = "#00e5ff"; g.fill(); g.lineWidth = 1.5; g.strokeStyle = "#000"; g.stroke();
      });
    }
    if (drawing) {
      g.strokeStyle = "#76ff03"; g.fillStyle = "#76ff03"; g.lineWidth = 2; g.beginPath();
      drawing.forEach(([x, y]) => g.lineTo(x * k, y * k)); g.stroke();
      drawing.forEach(([x, y]) => { g.beginPath(); g.arc(x * k, y * k, 4, 0, 7); g.fill(); });
    }
  }
  function scenePoint(ev) {
    const c = $("overlay"), r = c.getBoundingClientRect();
    return [(ev.clientX - r.left) / r.width * P.state.scene.width, (ev.clientY - r.top) / r.height * P.state.scene.height];
  }
  function pixelsPerScreenPx() { const r = $("overlay").getBoundingClientRect(); return P.state.scene.width / Math.max(1, r.width); }
  function segDist(p, a, b) {
    const dx = b[0] - a[0], dy = b[1] - a[1], L = dx * dx + dy * dy;
    const t = L ? Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / L)) : 0;
    return Math.hypot(p[0] - a[0] - t * dx, p[1] - a[1] - t * dy);
  }
  function nearestSkeleton(p) {
    const pose = P.pose && P.pose.length === 2 * P.offsets[P.offsets.length - 1] ? P.pose : null;
    let best = null, bd = 12 * pixelsPerScreenPx();
    P.skel.forEach((s, i) => {
      const pts = pose ? Array.from({ length: P.offsets[i + 1] - P.offsets[i] }, (_, j) => [pose[2 * (P.offsets[i] + j)], pose[2 * (P.offsets[i] + j) + 1]]) : restPoints(s);
      for (let j = 1; j < pts.length; j++) { const d = segDist(p, pts[j - 1], pts[j]); if (d < bd) { bd = d; best = s.name; } }
    });
    return best;
  }
  function onDown(ev) {
    if (!P.state) return;
    const p = scenePoint(ev);
    if (drawing) { drawing.push(p); drawOverlay(); return; }
    const s = selectedSkeleton();
    if (s && P.state.layers[s.layer].editable) {
      const rest = restPoints(s), tol = 8 * pixelsPerScreenPx();
      let j = -1, best = tol;
      rest.forEach(([x, y], i) => { const dd = Math.hypot(x - p[0], y - p[1]); if (dd <= best) { best = dd; j = i; } });
      if (j >= 0) { drag = { name: s.name, index: j, points: rest, moved: false }; ev.preventDefault(); return; }
    }
    select(nearestSkeleton(p));
  }
  function onMove(ev) {
    if (!drag) return;
    drag.points[drag.index] = scenePoint(ev); drag.moved = true; drawOverlay();
  }
  async function onUp() {
    if (!drag) return;
    const d = drag; drag = null;
    if (!d.moved) return;
    const s = P.skel.find((q) => q.name === d.name), o = P.state.layers[s.layer].offset;
    const pts = d.points.map(([x, y]) => [Math.round((x - o[0]) * 100) / 100, Math.round((y - o[1]) * 100) / 100]);
    await patch({ skeletons: { [d.name]: { points: pts } } });
    drawOverlay();
  }
  async function finishDrawing() {
    const pts = drawing; drawing = null; $("draw").classList.remove("on"); $("draw").textContent = "Draw new"; $("draw-hint").textContent = "";
    if (!pts || pts.length < 2) { drawOverlay(); return; }
    const li = parseInt($("draw-layer").value, 10), o = P.state.layers[li].offset;
    const r = await patch({ add: [{ layer: li, points: pts.map(([x, y]) => [Math.round((x - o[0]) * 100) / 100, Math.round((y - o[1]) * 100) / 100]) }] });
    if (r.ok) { const all = skeletons().filter((s) => s.layer === li); select(all[all.length - 1].name); }
    drawOverlay();
  }

  // ------------------------------------------------------------------ plots
  async function loadMotion() {
    const s = selectedSkeleton();
    if (!s) { plot($("sway"), [], null); plot($("spectrum"), [], null); return; }
    const rev = P.rev, r = await api(`/api/motion/${encodeURIComponent(s.name)}`);
    if (!r.ok || rev !== P.rev) return;
    const m = r.data, fmax = Math.min(m.fps / 2, Math.max(3 * m.frequency, 2));
    plot($("sway"), m.sway.map((v, i) => [i, v]), null, `${m.name}: ${m.frames} frames`);
    const spec = m.freqs.map((f, i) => [f, m.spectrum[i]]).filter(([f]) => f <= fmax);
    plot($("spectrum"), spec, m.frequency, `resonance peak ${m.peak.toFixed(3)} Hz; frequency ${m.frequency} Hz`);
  }
  function plot(c, pts, marker, label) {
    const g = c.getContext("2d"), W = c.width, H = c.height, pad = 18;
    g.clearRect(0, 0, W, H);
    if (!pts.length) return;
    const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
    const x0 = Math.min(...xs), x1 = Math.max(...xs) || 1, y0 = Math.min(0, ...ys), y1 = Math.max(...ys, y0 + 1e-9);
    const X = (x) => pad + (x - x0) / (x1 - x0 || 1) * (W - 2 * pad), Y = (y) => H - pad - (y - y0) / (y1 - y0 || 1) * (H - 2 * pad);
    g.strokeStyle = "#555"; g.beginPath(); g.moveTo(pad, Y(0)); g.lineTo(W - pad, Y(0)); g.stroke();
    if (marker !== null) { g.strokeStyle = "#ff4081"; g.beginPath(); g.moveTo(X(marker), pad); g.lineTo(X(marker), H - pad); g.stroke(); }
    g.strokeStyle = "#4fc3f7"; g.beginPath(); pts.forEach(([x, y]) => g.lineTo(X(x), Y(y))); g.stroke();
    g.fillStyle = "#aaa"; g.font = "11px sans-serif";
    g.fillText(label || "", pad, 12); g.fillText(`${y1.toPrecision(3)}`, 2, pad + 4); g.fillText(`${x1.toPrecision(3)}`, W - pad - 24, H - 4);
  }

  // ------------------------------------------------------------------ wiring
  buildFields($("skeleton-fields"), "skeleton", SKEL);
  buildFields($("wind-fields"), "wind", WIND);
  buildFields($("scene-fields"), "scene", SCENE);
  $("play").onclick = () => { P.playing = !P.playing; $("play").textContent = P.playing ? "Pause" : "Play"; };
  $("scrub").oninput = () => { P.playing = false; $("play").textContent = "Play"; P.frame = parseInt($("scrub").value, 10); P.shownRev = -1; };
  $("rig").onchange = () => { P.overlay = $("rig").checked; drawOverlay(); };
  $("skeletons").onchange = () => select($("skeletons").value);
  $("delete").onclick = async () => { const s = P.selected; if (s && (await patch({ remove: [s] })).ok) select(null); };
  $("draw").onclick = () => {
    if (drawing) { finishDrawing(); return; }
    drawing = []; $("draw").classList.add("on"); $("draw").textContent = "Finish";
    $("draw-hint").textContent = "click points on the picture, root first; Finish (or Enter) adds the skeleton, Escape cancels";
  };
  document.addEventListener("keydown", (ev) => {
    if (!drawing) return;
    if (ev.key === "Enter") finishDrawing();
    if (ev.key === "Escape") { drawing = null; $("draw").classList.remove("on"); $("draw").textContent = "Draw new"; $("draw-hint").textContent = ""; drawOverlay(); }
  });
  $("save").onclick = async () => {
    const r = await api("/api/save", "POST");
    if (r.ok) { message(`saved ${r.data.saved}`); refresh(); } else message(r.data.error || `HTTP ${r.status}`, true);
  };
  const ov = $("overlay");
  ov.addEventListener("mousedown", onDown); window.addEventListener("mousemove", onMove); window.addEventListener("mouseup", onUp);
  refresh().then(() => requestAnimationFrame(tick));
})();
