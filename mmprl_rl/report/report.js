// The map report's script: draws the nested grid, answers hover and click, plots the run's
// metrics and the adaptation runs. Vanilla JS and canvas; no network. Data: the JSON in
// #report-data (mmprl_rl/report/data.py describes its fields). When the map is drawn and
// the handlers are in place it sets window.reportReady = true; window.report exposes the
// counts and helpers the tests read.
(function () {
  "use strict";
  const D = JSON.parse(document.getElementById("report-data").textContent);
  const M = D.map, E = D.elites, COL = D.colour;
  const shape = M.shape, ndim = shape.length, R = M.rows, C = M.cols;
  const n = E.index.length;
  const SVG_FONT = "11px system-ui, sans-serif";

  // -- lookups ---------------------------------------------------------------------------
  const slotAtPixel = new Int32Array(R * C).fill(-1);  // nested image (row * C + col) -> slot
  const slotOfIndex = new Int32Array(M.num_cells).fill(-1);  // flat cell -> slot
  for (let i = 0; i < n; i++) {
    slotAtPixel[E.row[i] * C + E.col[i]] = i;
    slotOfIndex[E.index[i]] = i;
  }
  const clipsOf = new Map();  // flat cell -> clip entries
  for (const clip of D.clips) {
    if (!clipsOf.has(clip.index)) clipsOf.set(clip.index, []);
    clipsOf.get(clip.index).push(clip);
  }
  const lut = new Uint8Array(256 * 3);
  for (let k = 0; k < 256 * 3; k++) lut[k] = parseInt(COL.lut.substr(2 * k, 2), 16);
  const emptyRGB = [1, 3, 5].map((k) => parseInt(COL.empty.substr(k, 2), 16));

  function coords(index) {
    const c = new Array(ndim);
    for (let d = ndim - 1; d >= 0; d--) { c[d] = index % shape[d]; index = Math.floor(index / shape[d]); }
    return c;
  }
  function rowColOf(index) {  // the nested position of any cell (empty ones too)
    const c = coords(index);
    let row = 0, col = 0;
    for (const d of M.y_dims) row = row * shape[d] + c[d];
    for (const d of M.x_dims) col = col * shape[d] + c[d];
    return [row, col];
  }
  function indexAt(row, col) {
    const c = new Array(ndim);
    for (let k = M.y_dims.length - 1; k >= 0; k--) { const d = M.y_dims[k]; c[d] = row % shape[d]; row = Math.floor(row / shape[d]); }
    for (let k = M.x_dims.length - 1; k >= 0; k--) { const d = M.x_dims[k]; c[d] = col % shape[d]; col = Math.floor(col / shape[d]); }
    let index = 0;
    for (let d = 0; d < ndim; d++) index = index * shape[d] + c[d];
    return index;
  }
  function colourOf(value) {
    const span = COL.vmax - COL.vmin;
    const t = span > 0 ? (value - COL.vmin) / span : 0.5;
    const k = Math.max(0, Math.min(255, Math.round(t * 255)));
    return [lut[3 * k], lut[3 * k + 1], lut[3 * k + 2]];
  }
  function fmt(v, digits) { return v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(digits); }
  function cellText(index) { return "(" + coords(index).join(", ") + ")"; }
  function el(tag, attrs, text) {
    const node = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) node.setAttribute(k, v);
    if (text !== undefined) node.textContent = text;
    return node;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }

  // -- the grid --------------------------------------------------------------------------
  const grid = document.getElementById("grid"), overlay = document.getElementById("overlay");
  const dpr = window.devicePixelRatio || 1;
  const px = Math.max(2, Math.min(40, Math.floor(Math.min(640, window.innerWidth - 520) / Math.max(R, C))) || 2);
  const W = C * px, H = R * px;
  for (const canvas of [grid, overlay]) {
    canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
    canvas.style.width = W + "px"; canvas.style.height = H + "px";
  }
  const base = document.createElement("canvas");  // one pixel per cell, exact colours
  base.width = C; base.height = R;
  let painted = 0;
  function drawBase() {
    const ctx = base.getContext("2d");
    const img = ctx.createImageData(C, R);
    const data = img.data;
    for (let p = 0; p < R * C; p++) {
      data[4 * p] = emptyRGB[0]; data[4 * p + 1] = emptyRGB[1]; data[4 * p + 2] = emptyRGB[2]; data[4 * p + 3] = 255;
    }
    painted = 0;
    for (let i = 0; i < n; i++) {
      const p = (R - 1 - E.row[i]) * C + E.col[i];  // row 0 at the bottom, as the heatmap
      const rgb = colourOf(E.distance[i]);
      data[4 * p] = rgb[0]; data[4 * p + 1] = rgb[1]; data[4 * p + 2] = rgb[2];
      painted++;
    }
    ctx.putImageData(img, 0, 0);
    const g = grid.getContext("2d");
    g.imageSmoothingEnabled = false;
    g.drawImage(base, 0, 0, grid.width, grid.height);
    g.save(); g.scale(dpr, dpr);
    for (const [dims, across] of [[M.x_dims, true], [M.y_dims, false]]) {
      const sizes = dims.map((d) => shape[d]);
      const total = sizes.reduce((a, b) => a * b, 1);
      for (const [level, width] of [[1, 1.5], [2, 0.6]]) {
        if (level >= sizes.length) continue;
        const block = sizes.slice(level).reduce((a, b) => a * b, 1);
        const outer = sizes.slice(1).reduce((a, b) => a * b, 1);
        g.strokeStyle = level === 1 ? "#333" : "#777"; g.lineWidth = width;
        g.beginPath();
        for (let k = block; k < total; k += block) {
          if (level === 2 && k % outer === 0) continue;
          if (across) { g.moveTo(k * px, 0); g.lineTo(k * px, H); }
          else { g.moveTo(0, H - k * px); g.lineTo(W, H - k * px); }
        }
        g.stroke();
      }
    }
    g.restore();
  }

  // Ticks of a nested axis, one row (across) or column (up) per nested entry: the outer
  // entry's values at its blocks along the whole axis, each inner entry's values in the
  // first block of the entry outside it (every block repeats them). Where a level's values
  // do not fit their spacing, its first block gets one "low…high" label instead.
  const measure = document.createElement("canvas").getContext("2d");
  measure.font = "11px system-ui, -apple-system, \"Segoe UI\", sans-serif";
  function axisLevels(dims) {
    return dims.map((d, level) => {
      const inner = dims.slice(level + 1).reduce((a, e) => a * shape[e], 1);
      const spacing = inner * px, values = M.bin_values[d].map(String);
      const widest = Math.max(...values.map((v) => measure.measureText(v).width));
      return { d, level, spacing, values, widest };
    });
  }
  function drawAxisTicks(dims, box, across) {
    clear(box);
    const levels = axisLevels(dims);
    // nearest the map the innermost entry, farthest the outermost: rows below the map top
    // down, columns left of it left to right
    for (const lv of across ? levels.slice().reverse() : levels) {
      const lane = el("div", { class: "tick-lane", "data-level": String(lv.level), "data-dim": String(lv.d),
        title: M.labels[lv.d] + (lv.level ? " (in the first block; every block repeats it)" : "") });
      box.appendChild(lane);
      const fits = across ? lv.spacing >= lv.widest + 4 : lv.spacing >= 13;
      const spans = [];
      if (fits) {
        lv.values.forEach((v, k) => {
          const span = el("span", { "data-level": String(lv.level) }, v);
          const at = (k + 0.5) * lv.spacing;
          if (across) { span.style.left = at + "px"; span.style.transform = "translateX(-50%)"; }
          else { span.style.top = (H - at) + "px"; span.style.transform = "translateY(-50%)"; }
          lane.appendChild(span); spans.push(span);
        });
      } else {
        const span = el("span", { "data-level": String(lv.level), class: "range" },
          lv.values[0] + "…" + lv.values[lv.values.length - 1]);
        if (across) span.style.left = "0px";
        else { span.style.top = (H - shape[lv.d] * lv.spacing) + "px"; }
        lane.appendChild(span); spans.push(span);
      }
      if (across) { lane.style.width = W + "px"; }
      else {
        lane.style.height = H + "px";
        lane.style.width = Math.ceil(Math.max(...spans.map((s) => s.offsetWidth))) + 6 + "px";
      }
    }
    if (across) box.style.width = W + "px";
    else box.style.height = H + "px";
  }
  function drawAxes() {
    const lab = (d) => M.labels[d];
    document.getElementById("x-label").textContent = "across: " + M.x_dims.map(lab).join(" > ");
    document.getElementById("y-label").textContent = "up: " + M.y_dims.map(lab).join(" > ");
    drawAxisTicks(M.x_dims, document.getElementById("x-ticks"), true);
    drawAxisTicks(M.y_dims, document.getElementById("y-ticks"), false);
    const axis = (dims) => dims.map((d, k) => lab(d) + " (entry " + d + ", " + M.low[d] + " to " + M.high[d] +
      (k === 0 ? ", blocks" : k === dims.length - 1 ? ", cells" : ", sub-blocks") + ")").join(" > ");
    document.getElementById("axes-legend").textContent = "Axes: each label names one entry of the " +
      (M.descriptor ? M.descriptor + " " : "") + "behaviour descriptor. Across, outer first: " + axis(M.x_dims) +
      ". Up, outer first: " + axis(M.y_dims) + ". The ticks farthest from the map give the outer entry's values " +
      "along the whole axis; nearer the map, each inner entry's values in the first block (every block repeats them; " +
      "\"low…high\" where they do not fit).";
    document.getElementById("layout-note").textContent =
      "Nested grid: the outer blocks are the first entry named on each axis, each block holds the next entries. " +
      n + " of " + M.num_cells + " cells hold an elite; grey cells are empty. A white dot marks a cell with a clip.";
  }

  function drawLegend() {
    const bar = document.getElementById("colour-bar").getContext("2d");
    for (let k = 0; k < 256; k++) {
      bar.fillStyle = "rgb(" + lut[3 * k] + "," + lut[3 * k + 1] + "," + lut[3 * k + 2] + ")";
      bar.fillRect(k, 0, 1, 14);
    }
    const ticks = document.getElementById("colour-ticks");
    for (const t of [0, 0.5, 1]) {
      const span = el("span", {}, fmt(COL.vmin + t * (COL.vmax - COL.vmin), 2) + (t === 1 ? " m" : ""));
      span.style.left = (t * 256) + "px";
      ticks.appendChild(span);
    }
    const keys = document.getElementById("legend-keys");
    const key = (colour, text) => {
      const k = el("span", { class: "key" });
      const s = el("span", { class: "swatch" }); s.style.background = colour;
      k.appendChild(s); k.appendChild(document.createTextNode(text)); keys.appendChild(k);
    };
    keys.appendChild(el("span", { class: "key" }, "colour: stored distance (" + COL.name + ")"));
    key(COL.empty, "empty cell");
    if (D.adaptation) key("#ff7f0e", "tested by M-BOA (scenario selected below)");
  }

  // -- overlay: clips, hover, selection, M-BOA's trials -----------------------------------
  let hovered = -1, selected = -1, scenario = null, runChoice = "all";
  function cellRect(index) {
    const [row, col] = rowColOf(index);
    return [col * px, (R - 1 - row) * px];
  }
  function drawOverlay() {
    const g = overlay.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, W, H);
    g.fillStyle = "#fff"; g.strokeStyle = "#000"; g.lineWidth = 0.5;
    for (const index of clipsOf.keys()) {
      const [x, y] = cellRect(index);
      g.beginPath(); g.arc(x + px / 2, y + px / 2, Math.max(1, px / 4), 0, 2 * Math.PI); g.fill(); g.stroke();
    }
    if (scenario !== null) drawTrials(g);
    for (const [index, colour, width] of [[hovered, "#000", 1.5], [selected, "#e01b24", 2.5]]) {
      if (index < 0) continue;
      const [x, y] = cellRect(index);
      g.strokeStyle = colour; g.lineWidth = width;
      g.strokeRect(x - 1, y - 1, px + 2, px + 2);
    }
  }
  function trialSequences() {  // [[flat cells in order], ...] for the chosen runs
    const runs = D.adaptation.runs[scenario];
    const pick = runChoice === "all" ? runs.run.map((_, k) => k) : [Number(runChoice)];
    return pick.map((k) => runs.tested ? runs.tested[k] : [M.best_index, runs.best_index[k]]);
  }
  function trialLabel(k) {  // without the order, the second mark is the run's best cell
    return D.adaptation.runs[scenario].tested ? String(k + 1) : k ? "best" : "1";
  }
  function drawTrials(g) {
    const seqs = trialSequences();
    const centre = (index) => { const [x, y] = cellRect(index); return [x + px / 2, y + px / 2]; };
    const single = seqs.length === 1;
    for (const seq of seqs) {
      if (single && seq.length > 1 && D.adaptation.runs[scenario].tested) {
        g.beginPath(); g.strokeStyle = "#ff7f0e"; g.lineWidth = 1.5;
        seq.forEach((index, k) => { const [x, y] = centre(index); if (k) g.lineTo(x, y); else g.moveTo(x, y); });
        g.globalAlpha = 0.7; g.stroke(); g.globalAlpha = 1;
      }
      for (const index of seq) {
        const [x, y] = centre(index);
        for (const [colour, width] of [["#000", 3.5], ["#ff7f0e", 2]]) {
          g.strokeStyle = colour; g.lineWidth = width;
          g.beginPath(); g.arc(x, y, Math.max(5, px * 1.2), 0, 2 * Math.PI); g.stroke();
        }
      }
    }
    if (single) {
      g.font = "bold 11px system-ui, sans-serif"; g.fillStyle = "#b34700";
      const seen = new Map();
      seqs[0].forEach((index, k) => {
        const [x, y] = centre(index);
        const shift = seen.get(index) || 0; seen.set(index, shift + 1);
        const [tx, ty] = [x + Math.max(5, px * 1.2) + 2, y - 3 + 11 * shift];
        g.strokeStyle = "#fff"; g.lineWidth = 3; g.strokeText(trialLabel(k), tx, ty);
        g.fillText(trialLabel(k), tx, ty);
      });
    }
  }

  // -- hover, click, details -------------------------------------------------------------
  const tooltip = document.getElementById("tooltip");
  function elapsed(seconds) {
    return seconds < 120 ? fmt(seconds, 1) + " s" : seconds < 7200 ? fmt(seconds / 60, 1) + " min" : fmt(seconds / 3600, 2) + " h";
  }
  function producerOf(slot) {  // data.py's producer_names: every agent_id of the map is named
    const a = E.agent[slot];
    return M.producers[String(a)] || (a >= 0 ? "agent " + a : "not an agent");
  }
  function roundOf(slot) {  // the rounds of metrics.csv that the elite's map update lies in
    if (!E.round_last || E.round_last[slot] < 0) return "";
    const a = E.round_first[slot], b = E.round_last[slot];
    return a === b ? " · round " + b : " · rounds " + a + "–" + b;
  }
  function addedText(slot) {  // the elites of one round share one time stamp (archive.add's)
    const when = new Date((E.wall_base + E.wall[slot]) * 1000).toISOString().slice(0, 19).replace("T", " ") + " UTC";
    const first = "the earliest elite still in the map (map update " + E.wall_base_map_update + ")";
    if (E.map_update[slot] === E.wall_base_map_update) return "added " + when + ": " + first;
    if (E.wall[slot] === 0) return "added " + when + ", in the same round as " + first + " (one time stamp a round)";
    return "added " + when + ", " + elapsed(E.wall[slot]) + " after " + first;
  }
  function describe(index, box) {
    clear(box);
    const slot = slotOfIndex[index];
    box.dataset.index = String(index);
    box.dataset.slot = String(slot);
    box.appendChild(el("div", { class: "cell-title" }, "cell " + cellText(index) + (slot < 0 ? ": empty" : "")));
    const table = el("table");
    const c = coords(index);
    const head = el("tr");
    for (const t of ["entry", "cell value", slot < 0 ? "" : "raw"]) head.appendChild(el("td", {}, t));
    table.appendChild(head);
    for (let d = 0; d < ndim; d++) {
      const tr = el("tr");
      tr.appendChild(el("td", {}, M.labels[d]));
      tr.appendChild(el("td", {}, String(M.bin_values[d][c[d]])));
      tr.appendChild(el("td", { "data-field": "raw" }, slot < 0 ? "" : String(E.raw[slot * ndim + d])));
      table.appendChild(tr);
    }
    if (slot < 0) { box.dataset.distance = ""; box.appendChild(table); return; }
    box.dataset.distance = String(E.distance[slot]);
    box.appendChild(el("div", { "data-field": "distance" }, "stored distance: " + fmt(E.distance[slot], 3) + " m"));
    if (E.reevaluated_episodes && E.reevaluated_episodes[slot] >= 0) {  // this elite's latest re-evaluation
      box.appendChild(el("div", { "data-field": "reevaluated" }, "re-evaluated: median " + fmt(E.reevaluated_median[slot], 3) +
        " m, mean " + fmt(E.reevaluated_mean[slot], 3) + " m over " + E.reevaluated_episodes[slot] +
        " fresh episodes (map update " + E.reevaluated_map_update[slot] + ")"));
    }
    for (const clip of clipsOf.get(index) || []) {
      box.appendChild(el("div", { "data-field": "fresh" }, "fresh episode in " + clip.scenario +
        (clip.kind === "best" ? " (the map's task)" : " (adaptation)") + ", seed " + clip.seed + ": " +
        fmt(clip.distance, 3) + " m" + (clip.fell ? " (fell at step " + clip.steps + ")" : "")));
    }
    box.appendChild(table);
    box.appendChild(el("div", { "data-field": "provenance" }, producerOf(slot) +
      (E.iteration[slot] >= 0 ? " · iteration " + E.iteration[slot] : "") + " · map update " + E.map_update[slot] +
      roundOf(slot)));
    box.appendChild(el("div", { class: "note", "data-field": "added" }, addedText(slot)));
  }
  function eventCell(ev) {
    const rect = grid.getBoundingClientRect();
    const col = Math.floor((ev.clientX - rect.left) / rect.width * C);
    const top = Math.floor((ev.clientY - rect.top) / rect.height * R);
    if (col < 0 || col >= C || top < 0 || top >= R) return -1;
    return indexAt(R - 1 - top, col);
  }
  grid.addEventListener("mousemove", (ev) => {
    const index = eventCell(ev);
    if (index < 0) return;
    if (index !== hovered) {
      hovered = index;
      describe(index, tooltip);
      const clips = clipsOf.get(index);
      tooltip.appendChild(el("div", { class: "note" }, clips ? "click to play its clip" : "no clip for this cell"));
      drawOverlay();
    }
    tooltip.hidden = false;
    const x = ev.clientX + 16, y = ev.clientY + 12;
    tooltip.style.left = Math.min(x, window.innerWidth - tooltip.offsetWidth - 8) + "px";
    tooltip.style.top = Math.min(y, window.innerHeight - tooltip.offsetHeight - 8) + "px";
  });
  grid.addEventListener("mouseleave", () => { tooltip.hidden = true; hovered = -1; drawOverlay(); });
  grid.addEventListener("click", (ev) => { const index = eventCell(ev); if (index >= 0) select(index); });

  function chooseClip(index) {
    const clips = clipsOf.get(index) || [];
    return clips.find((c) => c.kind === "adaptation" && c.scenario === scenario) ||
      clips.find((c) => c.kind === "best") || clips[0] || null;
  }
  function showClip(clip) {
    const box = document.getElementById("clip");
    clear(box);
    box.dataset.clip = clip ? clip.id : "";
    if (!clip) {
      const clips = D.clips.length;
      box.appendChild(el("p", { class: "note", "data-field": "no-clip" }, "No clip for this cell: clips are rendered for the " +
        "map's best cells and the cells M-BOA tried (" + clips + " in this report; recipes/map_report.py --clips K)."));
      return;
    }
    const img = el("img", { alt: "clip of cell " + cellText(clip.index) });
    img.src = "data:" + clip.mime + ";base64," + document.getElementById(clip.id).textContent;
    box.appendChild(img);
    box.appendChild(el("p", { class: "note" }, "Scenario " + clip.scenario + (clip.kind === "best" ? " (the map's task)" : "") +
      ", seed " + clip.seed + ": first " + fmt(clip.seconds, 1) + " s shown; the whole episode went " + fmt(clip.distance, 3) +
      " m in " + clip.steps + " steps" + (clip.fell ? " and fell." : ".")));
    const others = (clipsOf.get(clip.index) || []).filter((c) => c !== clip);
    for (const other of others) {
      const b = el("button", {}, "play in " + other.scenario);
      b.addEventListener("click", () => showClip(other));
      box.appendChild(b);
    }
  }
  function select(index) {
    selected = index;
    describe(index, document.getElementById("details-body"));
    document.getElementById("details-body").classList.remove("note");
    showClip(slotOfIndex[index] < 0 ? null : chooseClip(index));
    drawOverlay();
  }

  // -- charts ----------------------------------------------------------------------------
  function niceTicks(lo, hi, count, integer) {  // integer: whole steps (trials, map updates, elites)
    if (!(hi > lo)) { hi = lo + 1; lo -= 1; }
    const raw = (hi - lo) / count, mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const step = Math.max(integer ? 1 : 0, [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw));
    const ticks = [];
    for (let t = Math.ceil(lo / step) * step; t <= hi + 1e-9 * step; t += step) ticks.push(t);
    return ticks;
  }
  function tickText(t) {
    const a = Math.abs(t);
    if (a >= 1e6) return (t / 1e6).toFixed(a >= 1e7 ? 0 : 1) + "M";
    if (a >= 1e4) return (t / 1e3).toFixed(0) + "k";
    return String(Math.round(t * 1000) / 1000);
  }
  function chart(parent, title, width, height) {
    const wrap = el("div");
    wrap.appendChild(el("div", { class: "chart-title" }, title));
    const canvas = el("canvas", { class: "chart", "data-title": title });
    canvas.width = width * dpr; canvas.height = height * dpr;
    canvas.style.width = width + "px"; canvas.style.height = height + "px";
    wrap.appendChild(canvas); parent.appendChild(wrap);
    const g = canvas.getContext("2d"); g.scale(dpr, dpr); g.font = SVG_FONT;
    return { g, width, height, canvas, left: 48, right: 8, top: 8, bottom: 30 };
  }
  function frame(c, xlo, xhi, ylo, yhi, xlabel, categories, integers) {  // integers: {x, y} of whole numbers
    const g = c.g, pw = c.width - c.left - c.right, ph = c.height - c.top - c.bottom;
    if (!(xhi > xlo)) { xhi = xlo + 1; }
    if (!(yhi > ylo)) { const m = Math.abs(ylo) || 1; ylo -= 0.1 * m; yhi = ylo + 0.2 * m; }
    const pad = 0.05 * (yhi - ylo); ylo -= pad; yhi += pad;
    c.X = (x) => c.left + (x - xlo) / (xhi - xlo) * pw;
    c.Y = (y) => c.top + ph - (y - ylo) / (yhi - ylo) * ph;
    g.strokeStyle = "#999"; g.lineWidth = 1; g.strokeRect(c.left, c.top, pw, ph);
    g.fillStyle = "#444"; g.textAlign = "right"; g.textBaseline = "middle";
    const whole = integers || {};
    const yTicks = niceTicks(ylo, yhi, 4, whole.y);
    c.canvas.dataset.yTicks = JSON.stringify(yTicks.map(tickText));
    for (const t of yTicks) {
      g.fillText(tickText(t), c.left - 4, c.Y(t));
      g.strokeStyle = "#eee"; g.beginPath(); g.moveTo(c.left + 1, c.Y(t)); g.lineTo(c.left + pw - 1, c.Y(t)); g.stroke();
    }
    g.textAlign = "center"; g.textBaseline = "top";
    if (categories) categories.forEach((name, k) => g.fillText(name, c.X(k + 1), c.top + ph + 3));
    else {
      const xTicks = niceTicks(xlo, xhi, 5, whole.x);
      c.canvas.dataset.xTicks = JSON.stringify(xTicks.map(tickText));
      for (const t of xTicks) g.fillText(tickText(t), c.X(t), c.top + ph + 3);
    }
    g.fillText(xlabel, c.left + pw / 2, c.top + ph + 16);
  }
  function finite(v) { return v !== null && v !== undefined && Number.isFinite(v); }
  function extent(arrays) {
    let lo = Infinity, hi = -Infinity;
    for (const a of arrays) for (const v of a) if (finite(v)) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
    return lo <= hi ? [lo, hi] : [0, 1];
  }
  function polyline(c, xs, ys, colour, width, dots) {
    const g = c.g; g.strokeStyle = colour; g.fillStyle = colour; g.lineWidth = width;
    g.beginPath(); let on = false;
    for (let k = 0; k < xs.length; k++) {
      if (!finite(xs[k]) || !finite(ys[k])) { on = false; continue; }
      if (on) g.lineTo(c.X(xs[k]), c.Y(ys[k])); else g.moveTo(c.X(xs[k]), c.Y(ys[k]));
      on = true;
    }
    g.stroke();
    if (dots) for (let k = 0; k < xs.length; k++) if (finite(xs[k]) && finite(ys[k])) {
      g.beginPath(); g.arc(c.X(xs[k]), c.Y(ys[k]), 3, 0, 2 * Math.PI); g.fill();
    }
  }
  function legend(c, items) {
    const g = c.g; g.textAlign = "left"; g.textBaseline = "middle";
    items.forEach(([text, colour], k) => {
      g.fillStyle = colour; g.fillRect(c.left + 6, c.top + 8 + 13 * k - 4, 10, 8);
      g.fillStyle = "#333"; g.fillText(text, c.left + 20, c.top + 8 + 13 * k);
    });
  }

  // -- map creation metrics (paper Fig. 3) -----------------------------------------------
  const X_AXES = [["map_updates", "map updates", 1], ["env_steps", "env steps", 1], ["wall_time", "wall time (min)", 1 / 60]];
  function drawMetrics() {
    const m = D.metrics, fresh = D.reevaluation;
    const box = document.getElementById("metrics-charts"); clear(box);
    const key = document.getElementById("metrics-x").value;
    const [, xlabel, scale] = X_AXES.find((a) => a[0] === key);
    const xs = m[key].map((v) => finite(v) ? v * scale : null);
    const fx = fresh && fresh[key] ? fresh[key].map((v) => finite(v) ? v * scale : null) : null;
    let mapX = null;  // where the map shown above was saved
    const mk = m.map_updates ? m.map_updates.findIndex((v) => v >= M.map_updates) : -1;
    if (mk >= 0) mapX = xs[mk];
    const panels = [["elites", [["num_elites", 1, "#1f77b4", "elites"]]],
      ["coverage (%)", [["coverage", 100, "#1f77b4", "coverage"]]],
      ["best distance (m)", [["obj_max", 1, "#ff7f0e", "stored best"]]],
      ["QD score (offset " + fmt(M.qd_offset, 1) + " m)", [["qd_score", 1, "#2ca02c", "QD score"]]]];
    for (const [title, series] of panels) {
      const present = series.filter((s) => m[s[0]]);
      if (!present.length) continue;
      const c = chart(box, title, 360, 210);
      const ys = present.map((s) => m[s[0]].map((v) => finite(v) ? v * s[1] : null));
      const extra = title.startsWith("best") && fresh && fresh.best_median && fx ? fresh.best_median : null;
      const [ylo, yhi] = extent(extra ? ys.concat([extra]) : ys);
      const [xlo, xhi] = extent([xs]);
      frame(c, xlo, xhi, ylo, yhi, xlabel, null, { x: key !== "wall_time", y: title === "elites" });
      present.forEach((s, k) => polyline(c, xs, ys[k], s[2], 1.5, false));
      const items = present.map((s) => [s[3], s[2]]);
      if (extra) { polyline(c, fx, extra, "#9467bd", 1, true); items.push(["re-evaluated best (median)", "#9467bd"]); }
      if (mapX !== null) {
        c.g.strokeStyle = "#e01b24"; c.g.setLineDash([3, 3]); c.g.beginPath();
        c.g.moveTo(c.X(mapX), c.top); c.g.lineTo(c.X(mapX), c.height - c.bottom); c.g.stroke(); c.g.setLineDash([]);
        items.push(["the map shown", "#e01b24"]);
      }
      legend(c, items);
    }
    box.dataset.charts = String(box.children.length);
  }

  // -- adaptation (paper Figs. 4, 5, 7) --------------------------------------------------
  function quantile(sorted, q) {
    const pos = (sorted.length - 1) * q, lo = Math.floor(pos), hi = Math.ceil(pos);
    return sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo);
  }
  function stats(values) {
    const s = values.filter(finite).slice().sort((a, b) => a - b);
    if (!s.length) return null;
    return { min: s[0], p25: quantile(s, 0.25), median: quantile(s, 0.5), p75: quantile(s, 0.75), max: s[s.length - 1] };
  }
  function boxes(c, groups, colour) {
    const g = c.g;
    groups.forEach((values, k) => {
      const s = stats(values); if (!s) return;
      const x = c.X(k + 1), w = 14;
      g.strokeStyle = colour; g.lineWidth = 1.2;
      g.beginPath(); g.moveTo(x, c.Y(s.min)); g.lineTo(x, c.Y(s.p25)); g.moveTo(x, c.Y(s.p75)); g.lineTo(x, c.Y(s.max)); g.stroke();
      g.strokeRect(x - w / 2, c.Y(s.p75), w, c.Y(s.p25) - c.Y(s.p75));
      g.lineWidth = 2; g.beginPath(); g.moveTo(x - w / 2, c.Y(s.median)); g.lineTo(x + w / 2, c.Y(s.median)); g.stroke();
      g.fillStyle = "rgba(0,0,0,0.35)";
      values.forEach((v, j) => { if (finite(v)) { g.beginPath(); g.arc(x + ((j % 5) - 2) * 2, c.Y(v), 1.8, 0, 2 * Math.PI); g.fill(); } });
    });
  }
  function star(g, x, y, r) {
    g.beginPath();
    for (let k = 0; k < 10; k++) {
      const a = -Math.PI / 2 + k * Math.PI / 5, rr = k % 2 ? r / 2.5 : r;
      if (k) g.lineTo(x + rr * Math.cos(a), y + rr * Math.sin(a)); else g.moveTo(x + rr * Math.cos(a), y + rr * Math.sin(a));
    }
    g.closePath(); g.fill();
  }
  function meanCurve(curves) {
    const length = Math.max(...curves.map((r) => r.length));
    const out = [];
    for (let t = 0; t < length; t++) {
      let sum = 0, count = 0;
      for (const r of curves) { if (!r.length) continue; const v = r[Math.min(t, r.length - 1)]; if (finite(v)) { sum += v; count++; } }
      out.push(count ? sum / count : null);
    }
    return out;
  }
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
  function drawAdaptation() {
    const A = D.adaptation, names = A.scenarios;
    const table = document.getElementById("adapt-table"); clear(table);
    const head = el("tr");
    for (const t of ["scenario", "runs", "trials: median [p25, p75]", "after adaptation (m): median [p25, p75]", "initial policy (m)", "stopped by", "diverged trials"])
      head.appendChild(el("th", {}, t));
    table.appendChild(head);
    for (const name of names) {
      const r = A.runs[name], t = stats(r.trials), p = stats(r.post), i = stats(r.initial);
      const stops = {};
      for (const s of r.stop) stops[s] = (stops[s] || 0) + 1;
      const tr = el("tr", { "data-scenario": name });
      if (name === scenario) tr.className = "selected";
      for (const v of [name, String(r.run.length), fmt(t.median, 1) + " [" + fmt(t.p25, 1) + ", " + fmt(t.p75, 1) + "]",
        fmt(p.median, 2) + " [" + fmt(p.p25, 2) + ", " + fmt(p.p75, 2) + "]", fmt(i.median, 2),
        Object.entries(stops).map(([k, v]) => k + " " + v).join(", "), String(r.diverged.reduce((a, b) => a + b, 0))])
        tr.appendChild(el("td", {}, v));
      tr.addEventListener("click", () => setScenario(name));
      table.appendChild(tr);
    }
    const box = document.getElementById("adapt-charts"); clear(box);
    const width = Math.max(320, Math.min(900, 60 + 46 * names.length));
    const post = chart(box, "distance after adaptation (m); star: the initial policy (paper Fig. 5)", width, 230);
    const [plo, phi] = extent(names.map((s) => A.runs[s].post).concat(names.map((s) => A.runs[s].initial)));
    frame(post, 0.5, names.length + 0.5, plo, phi, "scenario", names);
    boxes(post, names.map((s) => A.runs[s].post), "#1f77b4");
    post.g.fillStyle = "#ff7f0e";
    names.forEach((s, k) => { const st = stats(A.runs[s].initial); if (st) star(post.g, post.X(k + 1), post.Y(st.median), 7); });
    const trials = chart(box, "trials until M-BOA stopped (paper Fig. 4)", width, 230);
    const [tlo, thi] = extent(names.map((s) => A.runs[s].trials));
    frame(trials, 0.5, names.length + 0.5, Math.min(0, tlo), thi, "scenario", names, { y: true });
    boxes(trials, names.map((s) => A.runs[s].trials), "#2ca02c");
    const curves = chart(box, "best distance so far (m), mean over runs (paper Fig. 7)" + (scenario ? "; thin: the runs of " + scenario : ""), 420, 230);
    const means = names.map((s) => meanCurve(A.runs[s].best_so_far));
    const thin = scenario ? A.runs[scenario].best_so_far : [];
    const length = Math.max(1, ...means.map((m) => m.length));
    const [clo, chi] = extent(means.concat(thin));
    frame(curves, 1, Math.max(2, length), clo, chi, "trials", null, { x: true });
    for (const run of thin) polyline(curves, run.map((_, k) => k + 1), run, "rgba(0,0,0,0.25)", 1, false);
    means.forEach((m, k) => polyline(curves, m.map((_, t) => t + 1), m, PALETTE[k % PALETTE.length],
      names[k] === scenario ? 3 : 1.5, false));
    legend(curves, names.slice(0, 10).map((s, k) => [s, PALETTE[k % PALETTE.length]]));
    if (A.curves) for (const [name, byRho] of Object.entries(A.curves)) {
      const c = chart(box, name + ": best distance so far for fixed rho (paper Fig. 7, --fig7)", 420, 230);
      const rhos = Object.keys(byRho).sort();
      const rm = rhos.map((rho) => meanCurve(byRho[rho]));
      const [lo, hi] = extent(rm);
      frame(c, 1, Math.max(2, Math.max(...rm.map((m) => m.length))), lo, hi, "trials", null, { x: true });
      rm.forEach((m, k) => polyline(c, m.map((_, t) => t + 1), m, PALETTE[k % PALETTE.length], 1.5, false));
      legend(c, rhos.map((rho, k) => ["rho = " + rho, PALETTE[k % PALETTE.length]]));
    }
    box.dataset.charts = String(box.children.length);
    drawRuns();
  }
  function cellLink(index, parent, label) {
    const a = el("span", { class: "cell-link", "data-index": String(index) }, label || cellText(index));
    a.addEventListener("click", () => select(index));
    parent.appendChild(a);
  }
  function drawRuns() {
    const box = document.getElementById("adapt-runs"); clear(box);
    if (scenario === null) { box.appendChild(el("p", { class: "note" }, "Select a scenario to draw the cells M-BOA tested on the map.")); return; }
    const r = D.adaptation.runs[scenario];
    box.dataset.scenario = scenario;
    if (!r.tested) box.appendChild(el("p", { class: "note" }, "These runs record no tested cells in order (runs.json without " +
      "trial_cells): the map shows each run's first trial (the map's best: M-BOA's first suggestion) and its best cell."));
    r.run.forEach((run, k) => {
      if (runChoice !== "all" && Number(runChoice) !== k) return;
      const p = el("div", { "data-run": String(run) });
      p.appendChild(document.createTextNode("run " + run + " (seed " + r.seed[k] + "): " + r.trials[k] + " trials (" + r.stop[k] +
        "), best " + fmt(r.post[k], 3) + " m at "));
      cellLink(r.best_index[k], p);
      p.appendChild(document.createTextNode(", initial " + fmt(r.initial[k], 3) + " m"));
      if (r.tested && r.tested[k]) {
        p.appendChild(document.createTextNode("; tested: "));
        r.tested[k].forEach((index, t) => {
          if (t) p.appendChild(document.createTextNode(" → "));
          const d = r.tested_distance && r.tested_distance[k] ? " " + fmt(r.tested_distance[k][t], 2) + " m" : "";
          cellLink(index, p, (t + 1) + ": " + cellText(index) + d);
        });
      }
      box.appendChild(p);
    });
  }
  function setScenario(name) {
    scenario = name || null;
    document.getElementById("scenario").value = scenario || "";
    const runSelect = document.getElementById("run"); clear(runSelect);
    runSelect.appendChild(el("option", { value: "all" }, "all runs"));
    if (scenario) D.adaptation.runs[scenario].run.forEach((run, k) => runSelect.appendChild(el("option", { value: String(k) }, "run " + run)));
    runChoice = "all";
    drawAdaptation(); drawOverlay();
    if (selected >= 0) select(selected);
  }

  // -- header ----------------------------------------------------------------------------
  function drawHeader() {
    const s = document.getElementById("summary");
    s.textContent = M.domain + " map: " + n + " elites in " + M.num_cells + " cells (" + fmt(100 * M.coverage, 2) +
      "% coverage), best stored distance " + fmt(M.best, 3) + " m, QD score " + fmt(M.qd_score, 1) + " (offset " +
      fmt(M.qd_offset, 1) + " m: each elite adds its distance minus the offset, never less than 0), " +
      M.map_updates + " map updates. " + (M.path ? "Map: " + M.path : "");
    const f = D.reevaluation;
    if (f && f.best_median && f.best_median.length) {
      const k = f.best_median.length - 1;
      const p = document.getElementById("reevaluation"); p.hidden = false;
      p.textContent = "Re-evaluated (the run's reevaluation.csv, at map update " + fmt((f.map_updates || [])[k], 0) + "): the best " +
        fmt(f.top ? f.top[k] : null, 0) + " elites re-run for " + fmt(f.episodes ? f.episodes[k] : null, 0) +
        " fresh episodes each; best median " + fmt(f.best_median[k], 3) + " m against a stored best of " +
        fmt(f.stored_best ? f.stored_best[k] : null, 3) + " m. Per cell, the hover shows " +
        (E.reevaluated_episodes ? "the elite's latest re-evaluation (the run's reevaluation_cells.csv) and " : "") +
        "the fresh episode of each clip.";
    }
  }

  // -- start -----------------------------------------------------------------------------
  drawHeader();
  drawBase();
  drawAxes();
  drawLegend();
  drawOverlay();
  if (D.metrics && X_AXES.some(([key]) => D.metrics[key])) {
    document.getElementById("metrics-section").hidden = false;
    const sel = document.getElementById("metrics-x");
    for (const [key, label] of X_AXES) if (D.metrics[key]) sel.appendChild(el("option", { value: key }, label));
    sel.addEventListener("change", drawMetrics);
    drawMetrics();
  }
  if (D.adaptation) {
    document.getElementById("adapt-section").hidden = false;
    const A = D.adaptation;
    document.getElementById("adapt-note").textContent = "From " + A.path + ": " + A.scenarios.length + " scenarios, " +
      (A.config.runs !== undefined ? A.config.runs + " runs each" : "") + (A.config.preset ? " (preset " + A.config.preset + ")" : "") + ".";
    const sel = document.getElementById("scenario");
    sel.appendChild(el("option", { value: "" }, "(none)"));
    for (const name of A.scenarios) sel.appendChild(el("option", { value: name }, name));
    sel.addEventListener("change", () => setScenario(sel.value));
    document.getElementById("run").addEventListener("change", (ev) => { runChoice = ev.target.value; drawRuns(); drawOverlay(); });
    setScenario(null);
  }

  window.report = {
    data: D,
    elites: n,
    painted: () => painted,
    // cells of the one-pixel-per-cell image whose colour is not the empty grey
    countPainted: () => {
      const px4 = base.getContext("2d").getImageData(0, 0, C, R).data;
      let count = 0;
      for (let p = 0; p < R * C; p++) {
        if (px4[4 * p] !== emptyRGB[0] || px4[4 * p + 1] !== emptyRGB[1] || px4[4 * p + 2] !== emptyRGB[2]) count++;
      }
      return count;
    },
    select: select,
    setScenario: setScenario,
    indexAt: indexAt,
  };
  grid.dataset.elites = String(n);
  grid.dataset.painted = String(painted);
  document.body.dataset.ready = "1";
  window.reportReadyMs = performance.now();  // since the start of navigation
  window.reportReady = true;
})();
