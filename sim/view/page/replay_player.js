
  // ---- playing ----
  function locate(t) {
    const k = Math.max(0, lastAtOrBefore(times, t));
    S.frame = k;
    const k2 = Math.min(F - 1, k + 1);
    const span = times[k2] - times[k];
    const a = span > 0 ? Math.min(1, Math.max(0, (t - times[k]) / span)) : 0;
    for (let i = 0; i < N; i++) {
      for (let d = 0; d < 2; d++) {
        const p = pos[(k * N + i) * 2 + d], q = pos[(k2 * N + i) * 2 + d];
        cur[2 * i + d] = Number.isNaN(q) || a === 0 ? p : Number.isNaN(p) ? q : p + (q - p) * a;
      }
    }
    planFrame = lastAtOrBefore(planTimes, t);
    beliefSample = lastAtOrBefore(beliefTimes, t);
  }
  const playButton = $("play"), speedSelect = $("speed"), slider = $("time"), clock = $("clock");
  slider.max = String(DURATION);
  function render() {
    drawView();
    slider.value = String(S.time);
    clock.textContent = `t = ${S.time.toFixed(digits)} / ${DURATION.toFixed(digits)} s`;
    playButton.innerHTML = S.playing ? "&#10074;&#10074; Pause" : "&#9654; Play";
    playButton.classList.toggle("playing", S.playing);
    S.renders++;
  }
  function setTime(t) {
    t = Math.min(DURATION, Math.max(0, Number(t) || 0));
    S.time = t; locate(t); render();
    return S.time;
  }
  let lastTick = null;
  function tick(now) {
    if (!S.playing) { lastTick = null; return; }
    if (lastTick !== null) {
      let t = S.time + (now - lastTick) / 1000 * S.speed;
      if (t >= DURATION) { t = DURATION; S.playing = false; }
      S.time = t; locate(t);
    }
    lastTick = now;
    render();
    if (S.playing) requestAnimationFrame(tick); else lastTick = null;
  }
  function play() {
    if (S.playing) return;
    if (S.time >= DURATION) setTime(0);
    S.playing = true; lastTick = null; render(); requestAnimationFrame(tick);
  }
  function pause() { S.playing = false; render(); }
  function setSpeed(x) {
    S.speed = Number(x) > 0 ? Number(x) : 1;
    if (![...speedSelect.options].some((o) => Number(o.value) === S.speed)) {
      const o = document.createElement("option"); o.value = String(S.speed); o.textContent = S.speed + "\u00d7"; speedSelect.appendChild(o);
    }
    speedSelect.value = [...speedSelect.options].find((o) => Number(o.value) === S.speed).value;
  }
  playButton.addEventListener("click", () => (S.playing ? pause() : play()));
  speedSelect.addEventListener("change", () => setSpeed(speedSelect.value));
  slider.addEventListener("input", () => setTime(Number(slider.value)));
  document.addEventListener("keydown", (e) => {
    if (e.target && (e.target.tagName === "SELECT" || e.target.tagName === "INPUT" && e.target.type !== "checkbox" && e.target.type !== "range")) return;
    if (e.code === "Space") { e.preventDefault(); S.playing ? pause() : play(); }
    else if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
      e.preventDefault(); pause();
      const k = Math.max(0, Math.min(F - 1, lastAtOrBefore(times, S.time) + (e.key === "ArrowRight" ? 1 : -1)));
      setTime(times[k]);
    }
  });
  let dragging = false;
  function seekCurves(ev) {
    const box = curvesCanvas.getBoundingClientRect(), mx = ev.clientX - box.left;
    const p = mx > panels[1].x0 ? panels[1] : panels[0];
    const frac = (mx - p.x0 - ML) / (PANEL_W - ML - MR);
    setTime(frac * DURATION);
  }
  curvesCanvas.addEventListener("mousedown", (ev) => { dragging = true; seekCurves(ev); });
  window.addEventListener("mousemove", (ev) => { if (dragging) seekCurves(ev); });
  window.addEventListener("mouseup", () => { dragging = false; });

  setSpeed(M.speed);
  setTime(0);

  window.gbpswarmReplay = {
    ready: true,
    setTime, play, pause, setSpeed, setToggle, selectBelief,
    robotPixel: (i) => [px(cur[2 * i]), py(cur[2 * i + 1])],
    worldToPixel: (x, y) => [px(x), py(y)],
    geometry: () => ({ width: MAP, height: MAP, pad: PAD, scale: SCALE, size_m: D, dpr: DPR }),
    links: () => linkList.map((l) => l.slice()),
    state: () => ({
      time: S.time, frame: S.frame, playing: S.playing, speed: S.speed, toggles: Object.assign({}, S.toggles),
      belief: S.belief, belief_sample: beliefSample, plan_frame: planFrame, duration: DURATION, n_robots: N,
      has_replay: HAS_PLANS || HAS_BELIEFS, links: linkList.length, renders: S.renders,
      belief_robots: KEPT_IDS.slice(), belief_kept: isKept(S.belief),
    }),
  };
  document.body.dataset.ready = "1";
})().catch((err) => fail("replay failed: " + (err && err.stack || err)));
