// hodata browse: the sample table (index.html) and the sample view (sample.html). No library,
// no network: the data come as scripts (rows.js, samples/N.js) that set window.HODATA_*.
"use strict";

const PAGE = 100;

function state() {
  // the view in the address: #{"f": {column: text}, "s": [column, 1 | -1], "p": page}
  try { return Object.assign({f: {}, s: null, p: 0}, JSON.parse(decodeURIComponent(location.hash.slice(1)) || "{}")); }
  catch (e) { return {f: {}, s: null, p: 0}; }
}

function setState(st) { history.replaceState(null, "", "#" + encodeURIComponent(JSON.stringify(st))); }

function cell(col, i) {
  if (col.kind === "str") { const c = col.codes[i]; return c < 0 ? null : col.dict[c]; }
  return col.values[i];
}

function matcher(col, text) {
  text = (text || "").trim();
  if (!text) return null;
  if (col.kind === "num") {
    const m = text.match(/^(-?[\d.eE+-]*)\s*\.\.\s*(-?[\d.eE+-]*)$/);
    if (m) {
      const lo = m[1] === "" ? -Infinity : Number(m[1]), hi = m[2] === "" ? Infinity : Number(m[2]);
      return i => { const v = col.values[i]; return v !== null && v >= lo && v <= hi; };
    }
    const x = Number(text);
    return i => col.values[i] === x;
  }
  if (col.kind === "bool") { const want = text === "true" || text === "1" ? 1 : 0; return i => col.values[i] === want; }
  if (col.exact) { const code = col.dict.indexOf(text); return i => col.codes[i] === code; }
  const low = text.toLowerCase();
  const hits = new Set(col.dict.map((w, c) => [w.toLowerCase().includes(low), c]).filter(x => x[0]).map(x => x[1]));
  return i => hits.has(col.codes[i]);
}

// the rows a filter state selects, sorted as it says (indices into the table)
function selected(data, st) {
  const tests = data.columns.map(c => matcher(c, st.f[c.name])).filter(Boolean);
  const out = [];
  for (let i = 0; i < data.n; i++) {
    let ok = true;
    for (const t of tests) { if (!t(i)) { ok = false; break; } }
    if (ok) out.push(i);
  }
  if (st.s) {
    const col = data.columns.find(c => c.name === st.s[0]);
    if (col) {
      const dir = st.s[1];
      const key = i => cell(col, i);
      out.sort((a, b) => {
        const x = key(a), y = key(b);
        if (x === y) return a - b;
        if (x === null) return 1; if (y === null) return -1;
        return (x < y ? -1 : 1) * dir;
      });
    }
  }
  return out;
}

function hasView(data, i) { return data.views === "all" || data._views.has(i); }

function prepare(data) {
  data._views = new Set(data.views === "all" ? [] : data.views);
  for (const c of data.columns) if (c.kind === "str") c.exact = c.dict.length <= 60;
  return data;
}

function hodataTable() {
  const data = prepare(window.HODATA_ROWS);
  document.getElementById("title").textContent = data.title;
  const names = document.getElementById("names"), filters = document.getElementById("filters");
  let st = state();
  const show = data.columns;
  for (const col of show) {
    const th = document.createElement("th");
    th.textContent = col.name;
    th.dataset.column = col.name;
    th.addEventListener("click", () => {
      st.s = st.s && st.s[0] === col.name ? (st.s[1] === 1 ? [col.name, -1] : null) : [col.name, 1];
      st.p = 0; render();
    });
    names.appendChild(th);
    const td = document.createElement("th");
    let input;
    if ((col.kind === "str" && col.exact) || col.kind === "bool") {
      input = document.createElement("select");
      const words = col.kind === "bool" ? ["true", "false"] : col.dict;
      input.appendChild(new Option("any", ""));
      for (const w of words) input.appendChild(new Option(w, w));
    } else {
      input = document.createElement("input");
      input.placeholder = col.kind === "num" ? "min..max" : "contains";
    }
    input.dataset.column = col.name;
    input.value = st.f[col.name] || "";
    input.addEventListener("change", () => { st.f[col.name] = input.value; st.p = 0; render(); });
    td.appendChild(input);
    filters.appendChild(td);
  }
  document.getElementById("clear").addEventListener("click", () => {
    st = {f: {}, s: null, p: 0};
    for (const el of filters.querySelectorAll("input, select")) el.value = "";
    render();
  });
  document.getElementById("prev").addEventListener("click", () => { st.p = Math.max(0, st.p - 1); render(); });
  document.getElementById("next").addEventListener("click", () => { st.p += 1; render(); });
  const keyCol = data.columns.find(c => c.name === "key");

  function render() {
    const rows = selected(data, st);
    const pages = Math.max(1, Math.ceil(rows.length / PAGE));
    st.p = Math.min(st.p, pages - 1);
    setState(st);
    document.getElementById("count").textContent = `${rows.length.toLocaleString("en")} of ${data.n.toLocaleString("en")} samples match`;
    document.getElementById("page").textContent = `page ${st.p + 1} of ${pages}`;
    for (const th of names.children) {
      th.className = st.s && st.s[0] === th.dataset.column ? (st.s[1] === 1 ? "sorted-up" : "sorted-down") : "";
    }
    const body = document.querySelector("#rows tbody");
    body.textContent = "";
    const hash = encodeURIComponent(JSON.stringify({f: st.f, s: st.s}));
    for (const i of rows.slice(st.p * PAGE, (st.p + 1) * PAGE)) {
      const tr = document.createElement("tr");
      tr.dataset.row = i;
      for (const col of show) {
        const td = document.createElement("td");
        const v = cell(col, i);
        if (col.kind === "num") td.className = "num";
        if (col === keyCol && hasView(data, i)) {
          const a = document.createElement("a");
          a.href = `sample.html?i=${i}#${hash}`;
          a.textContent = v;
          td.appendChild(a);
        } else {
          td.textContent = v === null ? "" : col.kind === "bool" ? (v ? "true" : "false") : String(v);
        }
        tr.appendChild(td);
      }
      body.appendChild(tr);
    }
  }
  render();
}

function loadScript(src) {
  return new Promise((ok, fail) => {
    const s = document.createElement("script");
    s.src = src; s.onload = ok; s.onerror = () => fail(new Error("cannot load " + src));
    document.head.appendChild(s);
  });
}

function hodataSample() {
  const data = prepare(window.HODATA_ROWS);
  const st = state();
  const i = Number(new URLSearchParams(location.search).get("i"));
  // previous / next within the filter the table was showing, among the rows that have a view
  const rows = selected(data, st).filter(j => hasView(data, j));
  const at = rows.indexOf(i);
  const go = j => { location.href = `sample.html?i=${j}${location.hash}`; };
  document.getElementById("back").href = "index.html" + location.hash;
  document.getElementById("position").textContent = at >= 0 ? `${at + 1} of ${rows.length} in the filter` : "";
  document.getElementById("before").disabled = at <= 0;
  document.getElementById("after").disabled = at < 0 || at >= rows.length - 1;
  document.getElementById("before").addEventListener("click", () => go(rows[at - 1]));
  document.getElementById("after").addEventListener("click", () => go(rows[at + 1]));
  loadScript(`samples/${i}.js`).then(() => showSample(window.HODATA_SAMPLE)).catch(e => {
    document.getElementById("key").textContent = "no view of this sample in this site (hodata browse --serve has every one)";
  });
}

function showSample(s) {
  document.title = s.key;
  document.getElementById("key").textContent = s.key;
  const facts = document.getElementById("facts");
  const add = (k, v) => { const tr = facts.insertRow(); tr.insertCell().textContent = k; tr.insertCell().textContent = v; };
  add("output", s.output); add("side", s.side); add("object", s.object_id || "—");
  for (const [k, v] of Object.entries(s.ids)) add(k, String(v));
  add("image", `${s.width} × ${s.height} ${s.image_format}`);
  add("conventions", typeof s.conventions === "string" ? s.conventions : JSON.stringify(s.conventions));
  for (const [k, v] of Object.entries(s.flags)) add(k, String(v));
  const arrays = document.getElementById("arrays");
  for (const [k, v] of Object.entries(s.arrays)) {
    const d = document.createElement("details");
    const sum = document.createElement("summary"); sum.textContent = k; d.appendChild(sum);
    const pre = document.createElement("pre");
    d.addEventListener("toggle", () => { if (!pre.textContent) pre.textContent = JSON.stringify(v, null, 1); });
    d.appendChild(pre);
    arrays.appendChild(d);
  }
  const img = document.getElementById("image"), canvas = document.getElementById("overlay");
  const missing = [];
  for (const box of document.querySelectorAll("input[data-layer]")) {
    if (!s.overlays[box.dataset.layer]) { box.disabled = true; box.checked = false; missing.push(box.parentNode.textContent.trim()); }
    box.addEventListener("change", draw);
  }
  document.getElementById("missing").textContent = missing.length ? "Not in this sample: " + missing.join(", ") + "." : "";
  img.onload = draw;
  img.src = "samples/" + s.image;
  view3d(document.getElementById("scene"), s);

  function draw() {
    const scale = img.clientWidth / s.width;
    canvas.width = img.clientWidth; canvas.height = img.clientHeight;
    const g = canvas.getContext("2d");
    g.clearRect(0, 0, canvas.width, canvas.height);
    const on = name => { const b = document.querySelector(`input[data-layer="${name}"]`); return b && b.checked; };
    const o = s.overlays;
    const dots = (pts, colour, r) => {
      g.fillStyle = colour;
      for (const [u, v] of pts) { g.fillRect(u * scale - r / 2, v * scale - r / 2, r, r); }
    };
    const rect = (b, colour) => {
      g.strokeStyle = colour; g.lineWidth = 2;
      g.strokeRect(b[0] * scale, b[1] * scale, (b[2] - b[0]) * scale, (b[3] - b[1]) * scale);
    };
    if (on("object_points")) dots(o.object_points, "#0080ff", 2);
    if (on("hand_verts")) dots(o.hand_verts, "#ff80c0", 2);
    if (on("hand_box")) rect(o.hand_box, "#ffffff");
    if (on("crop")) rect(o.crop, "#00c800");
    if (on("joints")) {
      const p = o.joints;
      g.lineWidth = 2;
      o.bones.forEach(([a, b], k) => {
        g.strokeStyle = o.finger_colours[Math.floor(k / 4)];
        g.beginPath(); g.moveTo(p[a][0] * scale, p[a][1] * scale); g.lineTo(p[b][0] * scale, p[b][1] * scale); g.stroke();
      });
      dots(p, "#ffff00", 5);
    }
    canvas.dataset.drawn = "1";
  }
}

// A small 3D viewer on a 2D canvas (no WebGL, so it draws in any browser, headless ones too):
// points, lines and depth-sorted flat-shaded triangles under a perspective camera that orbits the
// hand. It starts looking along the camera's axis, centred on the hand, so the first view is the image's.
function view3d(canvas, s) {
  const sc = s.scene, o = s.overlays;
  if (!sc || !sc.joints) { canvas.replaceWith(Object.assign(document.createElement("p"), {textContent: "No 3D joints in this sample."})); return; }
  const J = sc.joints;
  const target = [0, 1, 2].map(k => J.reduce((a, p) => a + p[k], 0) / J.length);
  const depth = Math.hypot(...target);
  let yaw = 0, pitch = 0, dist = depth, drag = null;
  const K = sc.K, W = s.width, H = s.height;
  // the frustum: the image corners at the hand's depth
  const corners = [[0, 0], [W, 0], [W, H], [0, H]].map(([u, v]) => [(u - K[0][2]) / K[0][0] * target[2], (v - K[1][2]) / K[1][1] * target[2], target[2]]);
  const obj = sc.object;
  function project(p) {
    // rotate about the target (yaw about y, then pitch about x), then look from `dist` behind it
    let x = p[0] - target[0], y = p[1] - target[1], z = p[2] - target[2];
    const cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    [x, z] = [cy * x + sy * z, -sy * x + cy * z];
    [y, z] = [cp * y - sp * z, sp * y + cp * z];
    z += dist;
    const f = canvas.width * K[0][0] / W;  // the image's field of view
    return z > 1e-4 ? [canvas.width / 2 + f * x / z, canvas.height / 2 + f * y / z, z, x, y] : null;
  }
  function draw() {
    const g = canvas.getContext("2d");
    g.clearRect(0, 0, canvas.width, canvas.height);
    if (obj) {
      const P = obj.verts.map(project);
      const tris = [];
      for (const [a, b, c] of obj.faces) {
        const pa = P[a], pb = P[b], pc = P[c];
        if (!pa || !pb || !pc) continue;
        // flat shading: how squarely the face looks at the viewer (|cos| of its view-space normal)
        const u = [pb[3] - pa[3], pb[4] - pa[4], pb[2] - pa[2]], v = [pc[3] - pa[3], pc[4] - pa[4], pc[2] - pa[2]];
        const n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        const facing = Math.abs(n[2]) / (Math.hypot(...n) || 1);
        tris.push([(pa[2] + pb[2] + pc[2]) / 3, pa, pb, pc, facing]);
      }
      tris.sort((u, v) => v[0] - u[0]);  // far to near
      for (const [, pa, pb, pc, facing] of tris) {
        const light = Math.round(120 + 110 * facing);
        g.fillStyle = `rgba(${light - 60}, ${light - 30}, ${light}, 0.85)`;
        g.beginPath(); g.moveTo(pa[0], pa[1]); g.lineTo(pb[0], pb[1]); g.lineTo(pc[0], pc[1]); g.closePath(); g.fill();
      }
    }
    g.strokeStyle = "#999"; g.lineWidth = 1;
    const eye = project([0, 0, 0]), C = corners.map(project);
    if (C.every(Boolean)) {
      g.beginPath();
      C.forEach((c, k) => { const d = C[(k + 1) % 4]; g.moveTo(c[0], c[1]); g.lineTo(d[0], d[1]); if (eye) { g.moveTo(eye[0], eye[1]); g.lineTo(c[0], c[1]); } });
      g.stroke();
    }
    if (sc.hand_verts) {
      g.fillStyle = "#ff80c0";
      for (const p of sc.hand_verts.map(project)) if (p) g.fillRect(p[0] - 1, p[1] - 1, 2, 2);
    }
    const Q = J.map(project);
    g.lineWidth = 3;
    o.bones.forEach(([a, b], k) => {
      if (!Q[a] || !Q[b]) return;
      g.strokeStyle = o.finger_colours[Math.floor(k / 4)];
      g.beginPath(); g.moveTo(Q[a][0], Q[a][1]); g.lineTo(Q[b][0], Q[b][1]); g.stroke();
    });
    g.fillStyle = "#d0b000";
    for (const p of Q) if (p) { g.beginPath(); g.arc(p[0], p[1], 3, 0, 2 * Math.PI); g.fill(); }
    canvas.dataset.drawn = String(Number(canvas.dataset.drawn || 0) + 1);
  }
  canvas.addEventListener("mousedown", e => { drag = [e.clientX, e.clientY, yaw, pitch]; });
  window.addEventListener("mouseup", () => { drag = null; });
  window.addEventListener("mousemove", e => {
    if (!drag) return;
    yaw = drag[2] + (e.clientX - drag[0]) * 0.01;
    pitch = Math.max(-1.5, Math.min(1.5, drag[3] - (e.clientY - drag[1]) * 0.01));
    draw();
  });
  canvas.addEventListener("wheel", e => { e.preventDefault(); dist = Math.max(0.05, dist * Math.exp(e.deltaY * 0.001)); draw(); }, {passive: false});
  canvas.addEventListener("dblclick", () => { yaw = 0; pitch = 0; dist = depth; draw(); });
  draw();
}
