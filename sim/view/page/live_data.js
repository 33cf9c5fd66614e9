
  // ---- live data: grows as the swarm reports ----
  const F = M.steps, DURATION = M.duration_s;
  function blank(Type, length) { const a = new Type(length); if (Type === Float32Array) a.fill(NaN); return a; }
  function grow(array, length) {  // doubling, so that appending stays cheap
    if (array.length >= length) return array;
    const out = blank(array.constructor, Math.max(length, 2 * array.length));
    out.set(array);
    return out;
  }
  let frames = 0, pos = blank(Float32Array, 64 * N * 2);
  let plans = null, goals = null, K = 0;
  const beliefTimes = [];
  let psi = new Uint8Array(0), visited = new Uint8Array(0);
  const S_ = { time_s: [], coverage: [], rms: [], found_fraction: [] };
  const HAS_PLANS = true, HAS_BELIEFS = KEPT > 0;  // beliefs: the kept robots' (KEPT_IDS), in rows of KEPT
