
  // ---- data ----
  const times = await unpack(RAW.frames.times, Float64Array);
  const pos = await unpack(RAW.frames.pos, Float32Array);
  const F = times.length, DURATION = F ? times[F - 1] : 0;
  const R = RAW.replay;
  let planTimes = null, plans = null, goals = null, K = 0, beliefTimes = null, psi = null, visited = null;
  if (R) {
    const dequant = (q) => {
      const out = new Float32Array(q.length);
      for (let i = 0; i < q.length; i++) out[i] = q[i] === 65535 ? NaN : R.quant_lo + q[i] * R.quant_step;
      return out;
    };
    if (R.plan_times) {
      planTimes = await unpack(R.plan_times, Float64Array);
      plans = dequant(await unpack(R.plans, Uint16Array));
      goals = dequant(await unpack(R.goals, Uint16Array));
      K = R.horizon;
    }
    if (R.belief_times) {
      beliefTimes = await unpack(R.belief_times, Float64Array);
      psi = undelta(await unpack(R.psi, Uint8Array), KEPT * CELLS);
      visited = undelta(await unpack(R.visited, Uint8Array), KEPT * CELLS);
      const size = beliefTimes.length * KEPT * CELLS;
      if (psi.length !== size || visited.length !== size)
        throw new Error(`the embedded beliefs hold ${psi.length} values, not ${beliefTimes.length} samples of ${KEPT} robots' ${CELLS} cells`);
    }
  }
  function undelta(a, stride) {
    for (let i = stride; i < a.length; i++) a[i] = (a[i] + a[i - stride]) & 255;
    return a;
  }
  const S_ = RAW.series;
  const HAS_PLANS = !!plans, HAS_BELIEFS = !!psi && KEPT > 0;
