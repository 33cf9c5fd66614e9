
  // ---- geometry ----
  const DPR = window.devicePixelRatio || 1;
  const MAP = 560, PAD = 14, SCALE = (MAP - 2 * PAD) / D;
  const RADIUS_PX = Math.max(3, M.robot_radius_m * SCALE);
  const px = (x) => PAD + x * SCALE, py = (y) => PAD + (D - y) * SCALE;
  function setup(canvas, w, h) {
    canvas.width = Math.round(w * DPR); canvas.height = Math.round(h * DPR);
    canvas.style.width = w + "px"; canvas.style.height = h + "px";
    const g = canvas.getContext("2d");
    g.setTransform(DPR, 0, 0, DPR, 0, 0);
    return g;
  }
  const mapCanvas = $("map"), beliefCanvas = $("belief-map"), curvesCanvas = $("curves");
  const mapCtx = setup(mapCanvas, MAP, MAP), beliefCtx = setup(beliefCanvas, MAP, MAP);
  const CW = 2 * MAP + 40, CH = 200;
  const curvesCtx = setup(curvesCanvas, CW, CH);
  const pathsCanvas = document.createElement("canvas");
  const pathsCtx = setup(pathsCanvas, MAP, MAP);

  const hue = (i) => (i * 137.508 + 200) % 360;
  const fill = [], stroke = [];
  for (let i = 0; i < N; i++) {
    fill.push(`hsl(${hue(i).toFixed(1)}, 85%, 55%)`);
    stroke.push(`hsl(${hue(i).toFixed(1)}, 90%, 35%)`);
  }

  function greyCanvas(grey, w, h, tint) {
    const c = document.createElement("canvas");
    c.width = w; c.height = h;
    const g = c.getContext("2d"), img = g.createImageData(w, h);
    for (let i = 0; i < w * h; i++) {
      let r = grey[i], gg = grey[i], b = grey[i];
      if (tint && tint[i]) { r = r * 0.55 + 40 * 0.45; gg = gg * 0.55 + 110 * 0.45; b = b * 0.55 + 235 * 0.45; }
      img.data[4 * i] = r; img.data[4 * i + 1] = gg; img.data[4 * i + 2] = b; img.data[4 * i + 3] = 255;
    }
    g.putImageData(img, 0, 0);
    return c;
  }

  // ---- state ----
  const S = {
    time: 0, frame: 0, playing: false, speed: M.speed, belief: "truth", renders: 0,
    toggles: { paths: true, plans: HAS_PLANS, goals: HAS_PLANS, links: true, comm: false, sensor: true },
  };
  const cur = new Float32Array(N * 2);
  let linkList = [], planFrame = -1, beliefSample = -1;

  function lastAtOrBefore(arr, t) {  // largest k with arr[k] <= t, or -1
    if (!arr || !arr.length || t < arr[0] - 1e-9) return -1;
    let lo = 0, hi = arr.length - 1;
    while (lo < hi) { const mid = (lo + hi + 1) >> 1; if (arr[mid] <= t + 1e-9) lo = mid; else hi = mid - 1; }
    return lo;
  }

  // ---- map ----
  // The paths so far live on their own layer, drawn on incrementally; snapshots of it every CHECK
  // frames make seeking back (or far ahead, once seen) cost at most CHECK frames of drawing.
  let pathsUpTo = -1;
  const CHECK = Math.max(100, Math.ceil(F / 12)), snapshots = [];
  function pathSegments(from, to) {
    pathsCtx.lineWidth = 1.6; pathsCtx.lineJoin = "round"; pathsCtx.lineCap = "round";
    for (let i = 0; i < N; i++) {
      pathsCtx.strokeStyle = stroke[i];
      pathsCtx.beginPath();
      let pen = false;
      for (let f = from; f <= to; f++) {
        const x = pos[(f * N + i) * 2], y = pos[(f * N + i) * 2 + 1];
        if (Number.isNaN(x)) { pen = false; continue; }
        if (pen) pathsCtx.lineTo(px(x), py(y)); else { pathsCtx.moveTo(px(x), py(y)); pen = true; }
      }
      pathsCtx.stroke();
    }
  }
  function updatePaths(k) {
    if (k === pathsUpTo) return;
    const c = Math.floor(k / CHECK);
    if (k < pathsUpTo || (snapshots[c] && c * CHECK > pathsUpTo)) {
      pathsCtx.save(); pathsCtx.setTransform(1, 0, 0, 1, 0, 0);
      pathsCtx.clearRect(0, 0, pathsCanvas.width, pathsCanvas.height);
      if (c > 0 && snapshots[c]) pathsCtx.drawImage(snapshots[c], 0, 0);
      pathsCtx.restore();
      pathsUpTo = c > 0 && snapshots[c] ? c * CHECK : -1;
    }
    while (pathsUpTo < k) {
      const from = Math.max(pathsUpTo, 0), to = Math.min(k, (Math.floor(from / CHECK) + 1) * CHECK);
      pathSegments(from, to);
      pathsUpTo = to;
      if (to % CHECK === 0 && !snapshots[to / CHECK]) {
        const snap = document.createElement("canvas");
        snap.width = pathsCanvas.width; snap.height = pathsCanvas.height;
        snap.getContext("2d").drawImage(pathsCanvas, 0, 0);
        snapshots[to / CHECK] = snap;
      }
    }
  }
  function circles(g, radius, strokeAlpha, fillAlpha, dashed) {
    g.save();
    g.lineWidth = 1;
    if (dashed) g.setLineDash([4, 4]);
    for (let i = 0; i < N; i++) {
      const x = cur[2 * i], y = cur[2 * i + 1];
      if (Number.isNaN(x)) continue;
      g.beginPath(); g.arc(px(x), py(y), radius * SCALE, 0, 2 * Math.PI);
      if (fillAlpha > 0) { g.globalAlpha = fillAlpha; g.fillStyle = fill[i]; g.fill(); }
      g.globalAlpha = strokeAlpha; g.strokeStyle = stroke[i]; g.stroke();
    }
    g.restore();
  }
  function computeLinks() {
    linkList = [];
    const r2 = M.comm_radius_m * M.comm_radius_m;
    for (let i = 0; i < N; i++) {
      const xi = cur[2 * i], yi = cur[2 * i + 1];
      if (Number.isNaN(xi)) continue;
      for (let j = i + 1; j < N; j++) {
        const dx = cur[2 * j] - xi, dy = cur[2 * j + 1] - yi;
        if (dx * dx + dy * dy <= r2) linkList.push([i, j]);
      }
    }
  }
  function drawRobots(g, radius, labels, highlight, faint) {
    if (labels) {
      g.font = "600 11px system-ui, sans-serif"; g.textBaseline = "middle"; g.lineWidth = 3;
      g.strokeStyle = "rgba(255,255,255,0.85)"; g.fillStyle = "#111";
      for (let i = 0; i < N; i++) {
        const x = cur[2 * i], y = cur[2 * i + 1];
        if (Number.isNaN(x)) continue;
        const lx = px(x) + radius + 3, ly = py(y) - radius - 2;
        g.strokeText(String(i), lx, ly); g.fillText(String(i), lx, ly);
      }
    }
    for (let i = 0; i < N; i++) {
      const x = cur[2 * i], y = cur[2 * i + 1];
      if (Number.isNaN(x)) continue;
      g.beginPath(); g.arc(px(x), py(y), radius, 0, 2 * Math.PI);
      g.globalAlpha = faint && i !== highlight ? 0.45 : 1;
      g.fillStyle = fill[i]; g.fill();
      g.lineWidth = 1.2; g.strokeStyle = "#111"; g.stroke();
      if (i === highlight) {
        g.beginPath(); g.arc(px(x), py(y), radius + 3, 0, 2 * Math.PI);
        g.lineWidth = 2; g.strokeStyle = "#fff"; g.stroke();
        g.beginPath(); g.arc(px(x), py(y), radius + 4.5, 0, 2 * Math.PI);
        g.lineWidth = 1.2; g.strokeStyle = "#111"; g.stroke();
      }
    }
    g.globalAlpha = 1;
  }
  function worldFrame(g) {
    g.fillStyle = "#f7f8fa"; g.fillRect(0, 0, MAP, MAP);
  }
  function grid(g) {
    if (SIDE > 60) return;
    g.save(); g.strokeStyle = "rgba(255,255,255,0.16)"; g.lineWidth = 1; g.beginPath();
    for (let c = 1; c < SIDE; c++) {
      const v = PAD + c * M.cell_m * SCALE;
      g.moveTo(v, PAD); g.lineTo(v, MAP - PAD); g.moveTo(PAD, v); g.lineTo(MAP - PAD, v);
    }
    g.stroke(); g.restore();
    g.strokeStyle = "#333"; g.lineWidth = 1; g.strokeRect(PAD - 0.5, PAD - 0.5, D * SCALE + 1, D * SCALE + 1);
  }
  function drawMap() {
    const g = mapCtx, T = S.toggles;
    worldFrame(g);
    if (fieldCanvas) {
      g.imageSmoothingEnabled = true;
      g.drawImage(fieldCanvas, PAD, PAD, D * SCALE, D * SCALE);
    } else { g.fillStyle = "#9aa0a8"; g.fillRect(PAD, PAD, D * SCALE, D * SCALE); }
    grid(g);
    g.save();
    g.beginPath(); g.rect(0, 0, MAP, MAP); g.clip();
    if (T.paths) {
      updatePaths(S.frame);
      g.globalAlpha = 0.8;
      g.drawImage(pathsCanvas, 0, 0, MAP, MAP);
      g.lineWidth = 1.6; g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const x = pos[(S.frame * N + i) * 2], y = pos[(S.frame * N + i) * 2 + 1];
        if (Number.isNaN(x) || Number.isNaN(cur[2 * i])) continue;
        g.strokeStyle = stroke[i]; g.beginPath(); g.moveTo(px(x), py(y)); g.lineTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.stroke();
      }
      g.globalAlpha = 1;
    }
    if (T.sensor) circles(g, M.sensor_radius_m, 0.7, 0.10, false);
    if (T.comm) circles(g, M.comm_radius_m, 0.55, 0, true);
    computeLinks();
    if (T.links) {
      g.save(); g.strokeStyle = "rgba(0, 215, 255, 0.85)"; g.lineWidth = 1.3; g.beginPath();
      for (const [i, j] of linkList) { g.moveTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.lineTo(px(cur[2 * j]), py(cur[2 * j + 1])); }
      g.stroke(); g.restore();
    }
    if (T.goals && goals && planFrame >= 0) {
      g.save(); g.setLineDash([3, 4]); g.lineWidth = 1; g.globalAlpha = 0.6;
      for (let i = 0; i < N; i++) {
        const gx = goals[(planFrame * N + i) * 2], gy = goals[(planFrame * N + i) * 2 + 1];
        if (Number.isNaN(gx) || Number.isNaN(cur[2 * i])) continue;
        g.strokeStyle = stroke[i]; g.beginPath(); g.moveTo(px(cur[2 * i]), py(cur[2 * i + 1])); g.lineTo(px(gx), py(gy)); g.stroke();
      }
      g.restore();
      g.save(); g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const gx = goals[(planFrame * N + i) * 2], gy = goals[(planFrame * N + i) * 2 + 1];
        if (Number.isNaN(gx)) continue;
        const X = px(gx), Y = py(gy), s = 5;
        g.beginPath(); g.moveTo(X - s, Y - s); g.lineTo(X + s, Y + s); g.moveTo(X - s, Y + s); g.lineTo(X + s, Y - s);
        g.strokeStyle = "#fff"; g.lineWidth = 4.5; g.stroke();
        g.strokeStyle = stroke[i]; g.lineWidth = 2.2; g.stroke();
      }
      g.restore();
    }
    if (T.plans && plans && planFrame >= 0) {
      g.save(); g.lineJoin = "round"; g.lineCap = "round";
      for (let i = 0; i < N; i++) {
        const base = (planFrame * N + i) * K * 2;
        if (Number.isNaN(plans[base])) continue;
        g.beginPath();
        for (let k = 0; k < K; k++) {
          const X = px(plans[base + 2 * k]), Y = py(plans[base + 2 * k + 1]);
          if (k) g.lineTo(X, Y); else g.moveTo(X, Y);
        }
        g.strokeStyle = "rgba(255,255,255,0.9)"; g.lineWidth = 5; g.stroke();
        g.strokeStyle = fill[i]; g.lineWidth = 3; g.stroke();
        g.fillStyle = stroke[i];
        for (let k = 1; k < K; k++) {
          g.beginPath(); g.arc(px(plans[base + 2 * k]), py(plans[base + 2 * k + 1]), 1.6, 0, 2 * Math.PI); g.fill();
        }
      }
      g.restore();
    }
    const sel = S.belief === "truth" ? -1 : S.belief;
    drawRobots(g, RADIUS_PX, N <= 30, sel, false);
    g.restore();
    mapCanvas.dataset.time = S.time.toFixed(3);
    mapCanvas.dataset.frame = String(S.frame);
  }

  // ---- belief ----
  let beliefKey = null, beliefCells = null;
  function beliefImage() {
    const key = S.belief + ":" + (S.belief === "truth" ? 0 : beliefSample);
    if (key === beliefKey) return beliefCells;
    beliefKey = key;
    const grey = new Uint8Array(CELLS), tint = new Uint8Array(CELLS);
    // cell index = row * SIDE + col, row along y (up); canvas rows go down
    const put = (src, off, dst) => {
      for (let r = 0; r < SIDE; r++) for (let c = 0; c < SIDE; c++) dst[(SIDE - 1 - r) * SIDE + c] = src[off + r * SIDE + c];
    };
    if (S.belief === "truth") { if (cellsTruth) put(cellsTruth, 0, grey); else grey.fill(150); }
    else if (!isKept(S.belief)) grey.fill(236);  // no map: the note says why
    else if (beliefSample >= 0) {
      const off = (beliefSample * KEPT + beliefRow[S.belief]) * CELLS;
      put(psi, off, grey);
      const v = new Uint8Array(CELLS); put(visited, off, v);
      for (let i = 0; i < CELLS; i++) tint[i] = v[i] ? 0 : 1;
    } else { grey.fill(255); tint.fill(1); }
    beliefCells = greyCanvas(grey, SIDE, SIDE, isKept(S.belief) ? tint : null);
    return beliefCells;
  }
  function drawBelief() {
    const g = beliefCtx;
    worldFrame(g);
    g.imageSmoothingEnabled = false;
    g.drawImage(beliefImage(), PAD, PAD, D * SCALE, D * SCALE);
    grid(g);
    const sel = S.belief === "truth" ? -1 : S.belief;
    g.save(); g.beginPath(); g.rect(0, 0, MAP, MAP); g.clip();
    if (sel >= 0 && !Number.isNaN(cur[2 * sel])) {
      const X = px(cur[2 * sel]), Y = py(cur[2 * sel + 1]);
      g.beginPath(); g.arc(X, Y, M.sensor_radius_m * SCALE, 0, 2 * Math.PI);
      g.fillStyle = "rgba(255, 200, 0, 0.15)"; g.fill(); g.strokeStyle = "rgba(255, 170, 0, 0.95)"; g.lineWidth = 1.5; g.stroke();
      g.beginPath(); g.arc(X, Y, M.comm_radius_m * SCALE, 0, 2 * Math.PI);
      g.setLineDash([4, 4]); g.strokeStyle = "rgba(0, 200, 255, 0.9)"; g.lineWidth = 1.2; g.stroke(); g.setLineDash([]);
    }
    drawRobots(g, RADIUS_PX, false, sel, sel >= 0);
    g.restore();
    const kept = isKept(S.belief);
    let title, legend;
    if (S.belief === "truth") {
      title = "True &psi; per cell <span>(minimum over each " + M.cell_m + " m cell: what the beliefs should reach)</span>";
      legend = HAS_BELIEFS ? "Pick a robot in <b>belief</b> (or click one on the map) to see its belief of the field." +
                             (KEPT < N ? ` The replay keeps the beliefs of ${keptRobots()}.` : "")
             : Array.isArray(M.belief_robots) && KEPT === 0
             ? "This run kept no robot's belief (run.replay_robots = 0): beliefs are unavailable."
             : "This run recorded no beliefs (no replay.npz, e.g. a hybrid-pso run): plans, goals and beliefs are unavailable.";
    } else if (!kept) {
      const note = notKeptNote(S.belief);
      title = `Robot ${S.belief}'s belief <span>(not kept)</span>`;
      legend = note + (KEPT <= 20 ? `: robot${KEPT === 1 ? "" : "s"} ${KEPT_IDS.join(", ")}.` : ".") +
               " Pick one in <b>belief</b> to see its belief of the field.";
      g.save();
      g.fillStyle = "#1d2430"; g.textAlign = "center"; g.textBaseline = "middle"; g.font = "600 14px system-ui, sans-serif";
      g.fillText(`Robot ${S.belief}'s belief is not kept`, MAP / 2, MAP / 2 - 11);
      g.font = "13px system-ui, sans-serif"; g.fillStyle = "#5e6878";
      g.fillText(`the replay keeps the beliefs of ${keptRobots()} (run.replay_robots)`, MAP / 2, MAP / 2 + 11);
      g.restore();
    } else {
      let seen = 0;
      if (beliefSample >= 0) {
        const off = (beliefSample * KEPT + beliefRow[S.belief]) * CELLS;
        for (let i = 0; i < CELLS; i++) seen += visited[off + i];
      }
      const at = beliefSample >= 0 ? beliefTimes[beliefSample].toFixed(1) + " s" : "none yet";
      title = `Robot ${S.belief}'s belief <span>(sample at ${at}; visited ${seen}/${CELLS} cells, ${(100 * seen / CELLS).toFixed(0)}%)</span>`;
      legend = "Grey: the robot's belief mean of &psi; per cell. <span class='swatch' style='background:#5f8fd9'></span>" +
               "blue tint: cells this robot has not visited (&zeta; = 0). Yellow: its r<sub>S</sub>; dashed cyan: its r<sub>C</sub>.";
    }
    $("belief-title").innerHTML = title;
    $("belief-legend").innerHTML = legend;
    beliefCanvas.dataset.belief = String(S.belief);
    beliefCanvas.dataset.sample = String(kept ? beliefSample : -1);
    beliefCanvas.dataset.kept = S.belief === "truth" ? "" : kept ? "1" : "0";
  }
  function keptRobots() { return `${KEPT} robot${KEPT === 1 ? "" : "s"}`; }
  function notKeptNote(i) {
    return `Robot ${i}'s belief is not kept: the replay keeps the beliefs of ${keptRobots()} (run.replay_robots)`;
  }

  // ---- curves ----
  const PANEL_W = (CW - 20) / 2, ML = 46, MR = 20, MT = 24, MB = 30;
  const panels = [
    { x0: 0, title: "coverage", lines: [["coverage", "#2563eb", []]], ymax: 1 },
    { x0: PANEL_W + 20, title: "RMS error of \u03c8", lines: [["rms", "#dc2626", []], ["rms_bound", "#6b7280", [5, 4]]], ymax: 0 },
  ];
  if (M.task === "source_seeking") panels[0].lines.push(["found_fraction", "#059669", [2, 3]]);
  function scaleCurves() {
    panels[1].ymax = 0;
    for (const v of S_.rms || []) if (v != null) panels[1].ymax = Math.max(panels[1].ymax, v);
    for (const v of S_.rms_bound || []) if (v != null) panels[1].ymax = Math.max(panels[1].ymax, v);
    panels[1].ymax = panels[1].ymax > 0 ? panels[1].ymax * 1.08 : 1;
  }
  scaleCurves();
  const names = { coverage: "coverage", found_fraction: "found fraction", rms: "RMS", rms_bound: "central fusion (bound)" };
  function niceStep(span, n) {
    const raw = span / Math.max(1, n), mag = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (m * mag >= raw) return m * mag;
    return 10 * mag;
  }
  const tx = (p, t) => p.x0 + ML + (DURATION > 0 ? t / DURATION : 0) * (PANEL_W - ML - MR);
  const ty = (p, v) => MT + (1 - v / p.ymax) * (CH - MT - MB);
  const curvesStatic = document.createElement("canvas");
  const csCtx = setup(curvesStatic, CW, CH);
  function drawCurvesStatic() {
    const g = csCtx;
    g.fillStyle = "#fff"; g.fillRect(0, 0, CW, CH);
    g.font = "11px system-ui, sans-serif";
    for (const p of panels) {
      const x1 = p.x0 + ML, x2 = p.x0 + PANEL_W - MR, y1 = MT, y2 = CH - MB;
      g.strokeStyle = "#e5e7eb"; g.fillStyle = "#5e6878"; g.lineWidth = 1;
      const ys = niceStep(p.ymax, 4);
      g.textAlign = "right"; g.textBaseline = "middle";
      for (let v = 0; v <= p.ymax + 1e-9; v += ys) {
        const Y = Math.round(ty(p, v)) + 0.5;
        g.beginPath(); g.moveTo(x1, Y); g.lineTo(x2, Y); g.stroke();
        g.fillText(+v.toFixed(3) + "", x1 - 5, Y);
      }
      const xs = niceStep(Math.max(DURATION, 1e-6), 6);
      g.textAlign = "center"; g.textBaseline = "top";
      for (let t = 0; t <= DURATION + 1e-9; t += xs) {
        const X = Math.round(tx(p, t)) + 0.5;
        g.beginPath(); g.moveTo(X, y1); g.lineTo(X, y2); g.stroke();
        g.fillText(+t.toFixed(2) + "", X, y2 + 4);
      }
      g.fillText("time (s)", (x1 + x2) / 2, y2 + 16);
      g.strokeStyle = "#9ca3af"; g.strokeRect(x1 + 0.5, y1 + 0.5, x2 - x1, y2 - y1);
      g.textAlign = "left"; g.textBaseline = "alphabetic"; g.fillStyle = "#1d2430"; g.font = "600 12px system-ui, sans-serif";
      g.fillText(p.title, x1, MT - 9);
      let lx = x1 + g.measureText(p.title).width + 18;
      g.font = "11px system-ui, sans-serif";
      for (const [key, color, dash] of p.lines) {
        const ts = S_.time_s || [], vs = S_[key] || [];
        if (!vs.some((v) => v != null)) continue;
        g.save(); g.strokeStyle = color; g.lineWidth = 1.8; g.setLineDash(dash); g.beginPath();
        let pen = false;
        for (let k = 0; k < ts.length; k++) {
          if (vs[k] == null) { pen = false; continue; }
          const X = tx(p, ts[k]), Y = ty(p, vs[k]);
          if (pen) g.lineTo(X, Y); else { g.moveTo(X, Y); pen = true; }
        }
        g.stroke();
        g.beginPath(); g.moveTo(lx, MT - 13); g.lineTo(lx + 16, MT - 13); g.stroke(); g.restore();
        g.fillStyle = "#5e6878"; g.fillText(names[key], lx + 20, MT - 9);
        lx += 20 + g.measureText(names[key]).width + 14;
      }
    }
  }
  drawCurvesStatic();
  function valueAt(key, t) {
    const ts = S_.time_s || [], vs = S_[key] || [];
    const k = lastAtOrBefore(ts, t);
    return k >= 0 ? vs[k] : null;
  }
  function drawCurves() {
    const g = curvesCtx;
    g.drawImage(curvesStatic, 0, 0, CW, CH);
    for (const p of panels) {
      const X = tx(p, S.time);
      g.save(); g.strokeStyle = "#f59e0b"; g.lineWidth = 2; g.beginPath(); g.moveTo(X, MT); g.lineTo(X, CH - MB); g.stroke(); g.restore();
      const parts = [];
      for (const [key, color] of p.lines) {
        const v = valueAt(key, S.time);
        if (v == null) continue;
        g.beginPath(); g.arc(X, ty(p, v), 3.5, 0, 2 * Math.PI); g.fillStyle = color; g.fill();
        g.strokeStyle = "#fff"; g.lineWidth = 1.5; g.stroke();
        parts.push(`${key === "rms_bound" ? "bound" : key === "found_fraction" ? "found" : key} ${v.toFixed(3)}`);
      }
      g.font = "11px system-ui, sans-serif"; g.fillStyle = "#1d2430"; g.textAlign = "right"; g.textBaseline = "alphabetic";
      g.fillText(parts.join("   "), p.x0 + PANEL_W - MR, MT - 9);
      g.textAlign = "left";
    }
  }

  // ---- controls ----
  const beliefSelect = $("belief");
  for (const i of KEPT_IDS) {  // the kept robots only: no other belief is there to show
    const o = document.createElement("option"); o.value = String(i); o.textContent = "robot " + i; beliefSelect.appendChild(o);
  }
  // a robot not kept, picked on the map or through the hook, is shown as such (not pickable here)
  const notKeptOption = document.createElement("option");
  notKeptOption.disabled = true;
  beliefSelect.disabled = !HAS_BELIEFS;
  for (const name of Object.keys(S.toggles)) {
    const box = $("toggle-" + name);
    const unavailable = (name === "plans" || name === "goals") && !HAS_PLANS;
    box.checked = S.toggles[name];
    box.disabled = unavailable;
    if (unavailable) box.parentElement.classList.add("disabled");
    box.addEventListener("change", () => { S.toggles[name] = box.checked; render(); });
  }
  if (!HAS_BELIEFS) beliefSelect.parentElement.classList.add("disabled");
  const digits = M.dt_s < 0.1 ? 2 : 1;
  function drawView() {
    drawMap(); drawBelief(); drawCurves();
    $("map-title").textContent = `(t = ${S.time.toFixed(digits)} s, ${linkList.length} radio link${linkList.length === 1 ? "" : "s"})`;
  }
  function selectBelief(which) {
    const i = which === "truth" || which === null ? "truth" : Number(which);
    S.belief = i === "truth" || !(Number.isInteger(i) && i >= 0 && i < N) || !HAS_BELIEFS ? "truth" : i;
    if (S.belief !== "truth" && !isKept(S.belief)) {
      notKeptOption.value = String(S.belief); notKeptOption.textContent = `robot ${S.belief} (not kept)`;
      beliefSelect.appendChild(notKeptOption);
    } else if (notKeptOption.parentNode) notKeptOption.remove();
    beliefSelect.value = String(S.belief);
    render();
  }
  function setToggle(name, on) {
    if (!(name in S.toggles)) throw new Error("no toggle " + name);
    const box = $("toggle-" + name);
    if (box.disabled) return;
    S.toggles[name] = !!on; box.checked = !!on; render();
  }
  beliefSelect.addEventListener("change", () => selectBelief(beliefSelect.value));
  function nearestRobot(ev) {
    const box = mapCanvas.getBoundingClientRect(), mx = ev.clientX - box.left, my = ev.clientY - box.top;
    let best = -1, bestD = Math.max(9, RADIUS_PX + 4);
    for (let i = 0; i < N; i++) {
      if (Number.isNaN(cur[2 * i])) continue;
      const d = Math.hypot(px(cur[2 * i]) - mx, py(cur[2 * i + 1]) - my);
      if (d <= bestD) { best = i; bestD = d; }
    }
    return best;
  }
  const tip = $("tip");
  mapCanvas.addEventListener("mousemove", (ev) => {
    const i = nearestRobot(ev);
    if (i < 0) { tip.hidden = true; mapCanvas.style.cursor = "crosshair"; return; }
    const belief = !HAS_BELIEFS ? "" : isKept(i) ? " · click: its belief" : " · its belief is not kept";
    tip.textContent = `robot ${i} · (${cur[2 * i].toFixed(1)}, ${cur[2 * i + 1].toFixed(1)}) m` + belief;
    tip.style.left = ev.clientX + 12 + "px"; tip.style.top = ev.clientY + 12 + "px"; tip.hidden = false;
    mapCanvas.style.cursor = HAS_BELIEFS && isKept(i) ? "pointer" : "default";
  });
  mapCanvas.addEventListener("mouseleave", () => { tip.hidden = true; });
  mapCanvas.addEventListener("click", (ev) => { const i = nearestRobot(ev); if (i >= 0 && HAS_BELIEFS) selectBelief(i); });
