
  // ---- the feed ----
  cur.fill(NaN);
  curvesCanvas.style.cursor = "default";
  const clock = $("clock");
  let done = false, connected = false, drawPending = false;
  function addFrame(t, values) {
    pos = grow(pos, (frames + 1) * N * 2);
    for (let k = 0; k < 2 * N; k++) pos[frames * 2 * N + k] = values[k] == null ? NaN : values[k];
    cur.set(pos.subarray(frames * 2 * N, (frames + 1) * 2 * N));
    S.frame = frames; S.time = t; frames++;
  }
  function setPlans(p, g) {
    K = p.length / (2 * N);
    plans = Float32Array.from(p, (v) => (v == null ? NaN : v));
    goals = Float32Array.from(g, (v) => (v == null ? NaN : v));
    planFrame = 0;
  }
  async function addBelief(b) {
    if (beliefTimes.length && beliefTimes[beliefTimes.length - 1] >= b.t) return;
    const k = beliefTimes.length, size = KEPT * CELLS;  // one sample: the kept robots' rows, in KEPT_IDS order
    const p = await unpack(b.psi, Uint8Array), v = await unpack(b.visited, Uint8Array);
    if (p.length !== size || v.length !== size)
      throw new Error(`a belief sample holds ${p.length} values, not ${KEPT} robots' ${CELLS} cells`);
    psi = grow(psi, (k + 1) * size); psi.set(p, k * size);
    visited = grow(visited, (k + 1) * size); visited.set(v, k * size);
    beliefTimes.push(b.t); beliefSample = k;
  }
  function curvesChanged() { scaleCurves(); drawCurvesStatic(); }
  async function receive(msg) {
    if (msg.kind === "history") {
      if (msg.feed !== M.feed) { location.reload(); return; }
      const all = await unpack(msg.p, Float32Array);
      for (let f = frames; f < msg.t.length; f++) addFrame(msg.t[f], all.subarray(f * 2 * N, (f + 1) * 2 * N));
      if (msg.plans) setPlans(msg.plans, msg.goals);
      if (msg.belief) await addBelief(msg.belief);
      for (const key of Object.keys(S_)) S_[key] = msg.series[key].slice();
      curvesChanged();
      done = msg.done;
    } else if (msg.kind === "step") {
      if (msg.f < frames) return;
      addFrame(msg.t, msg.p);
      if (msg.plans) setPlans(msg.plans, msg.goals);
      if (msg.belief) await addBelief(msg.belief);
      if (msg.sample) { for (const key of Object.keys(S_)) S_[key].push(msg.sample[key]); curvesChanged(); }
    } else if (msg.kind === "done") done = true;
    redraw();
  }
  function redraw() {  // at most once a frame, however fast the swarm reports
    if (drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => { drawPending = false; render(); });
  }
  function render() {
    drawView();
    const state = done ? "finished" : connected ? "live" : "disconnected";
    clock.textContent = frames ? `${state} · t = ${S.time.toFixed(digits)} / ${DURATION.toFixed(digits)} s`
                               : connected ? "waiting for the swarm\u2026" : "connecting\u2026";
    S.renders++;
    Object.assign(hook, {
      frames, done, connected, renders: S.renders, samples: S_.time_s.length,
      frame: frames ? { index: S.frame, t: S.time, positions: Array.from({ length: N }, (_, i) =>
        Number.isNaN(cur[2 * i]) ? null : [cur[2 * i], cur[2 * i + 1]]) } : null,
      links: linkList.map((l) => l.slice()),
      toggles: Object.assign({}, S.toggles),
      belief: S.belief, belief_sample: beliefSample, belief_time: beliefSample >= 0 ? beliefTimes[beliefSample] : null,
      belief_robots: KEPT_IDS.slice(), belief_kept: isKept(S.belief),
    });
  }
  const hook = window.gbpswarmWatch = {
    ready: true, setToggle, selectBelief,
    series: () => JSON.parse(JSON.stringify(S_)),
    robotPixel: (i) => [px(cur[2 * i]), py(cur[2 * i + 1])],
    worldToPixel: (x, y) => [px(x), py(y)],
    geometry: () => ({ width: MAP, height: MAP, pad: PAD, scale: SCALE, size_m: D, dpr: DPR }),
  };
  render();
  let chain = Promise.resolve();
  const source = new EventSource("events");
  source.onopen = () => { connected = true; redraw(); };
  source.onerror = () => { connected = false; redraw(); };
  source.onmessage = (event) => {
    const msg = JSON.parse(event.data);
    chain = chain.then(() => receive(msg)).catch((err) => fail("live view failed: " + (err && err.stack || err)));
  };
  document.body.dataset.ready = "1";
})().catch((err) => fail("live view failed: " + (err && err.stack || err)));
