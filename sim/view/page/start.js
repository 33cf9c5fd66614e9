
"use strict";
function fail(message) {
  const box = document.getElementById("error");
  box.textContent = message;
  box.hidden = false;
  document.body.dataset.ready = "error";
}
(async function () {
  const $ = (id) => document.getElementById(id);
  if (typeof DecompressionStream === "undefined" || typeof Blob.prototype.stream !== "function") {
    fail("This browser cannot inflate the embedded data (no DecompressionStream): open this page in a current " +
         "Chrome, Edge, Firefox or Safari.");
    return;
  }
  const RAW = JSON.parse($("gbpswarm-data").textContent);
  async function unpack(b64, Type) {
    if (b64 == null) return null;
    const text = atob(b64);
    const bytes = new Uint8Array(text.length);
    for (let i = 0; i < text.length; i++) bytes[i] = text.charCodeAt(i);
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    return new Type(await new Response(stream).arrayBuffer());
  }
  const M = RAW.meta, N = M.n_robots, D = M.size_m, SIDE = M.side, CELLS = SIDE * SIDE;
  // The robots whose beliefs the page holds (meta.belief_robots, ascending ids; run.replay_robots):
  // KEPT of them, robot i's belief at row beliefRow[i] of each sample, so at offset
  // (sample * KEPT + beliefRow[i]) * CELLS of psi and visited; beliefRow[i] = -1: not kept.
  const KEPT_IDS = Array.isArray(M.belief_robots) ? M.belief_robots : [], KEPT = KEPT_IDS.length;
  const beliefRow = new Int32Array(N).fill(-1);
  KEPT_IDS.forEach((id, row) => { if (id >= 0 && id < N) beliefRow[id] = row; });
  const isKept = (i) => i !== "truth" && i >= 0 && i < N && beliefRow[i] >= 0;
  let fieldCanvas = null;
  if (RAW.field) {
    const grey = await unpack(RAW.field.grey, Uint8Array);
    fieldCanvas = greyCanvas(grey, RAW.field.width, RAW.field.height, null);
  }
  const cellsTruth = await unpack(RAW.cells_truth, Uint8Array);
